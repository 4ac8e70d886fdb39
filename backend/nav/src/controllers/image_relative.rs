//! The image-relative baseline (GNM-style, not learnt) in a simulated episode.

use mnav_protocol::api::Velocity;
use mnav_sim::episode::{Controller, Observation};
use mnav_sim::navigation::NavigationMap;
use mnav_sim::scene::Scene;
use nalgebra::{Isometry2, Point2, Rotation2, Vector2};

use super::steering::BearingSteering;
use super::{EpisodeView, SearchTurn, ViewMatching};

/// The image-relative baseline (GNM-style, not learnt): localise to the nearest map image (the
/// published oracle), take the next image toward the goal along the teach sequence as the subgoal,
/// estimate where the subgoal camera is from the matched 3D points of the two views (a 2-D rigid fit
/// on the floor plane) and drive toward it.
pub struct ImageRelativeController<'a> {
    view: EpisodeView<'a>,
    steering: BearingSteering,
    search: SearchTurn,
    /// The map image localised to at the previous step: localisation searches a temporal window
    /// after it (as GNM deployments do), so a route that passes a place twice does not send the
    /// robot back.
    localised: Option<usize>,
}

/// Map images a localisation may move ahead (toward the goal) of the previous one, or back.
const WINDOW_AHEAD: usize = 4;
const WINDOW_BACK: usize = 1;

impl<'a> ImageRelativeController<'a> {
    pub fn new(scene: &'a Scene, nav: &'a NavigationMap) -> Self {
        Self {
            view: EpisodeView::new(scene, nav, ViewMatching::Oracle),
            steering: BearingSteering::default(),
            search: SearchTurn::default(),
            localised: None,
        }
    }

    /// The subgoal camera's floor position `(x right, z forward)` in the current camera frame.
    fn subgoal_offset(&mut self, observation: &Observation) -> Option<[f32; 2]> {
        let config = self.view.nav.config();
        let camera = config.camera;
        self.view.render(&observation.pose);
        let goal_frame = self.view.nav.goal.frame as usize;
        let frames = self.view.nav.recording.frames.len();
        let candidates = self.view.nav.candidates(&observation.pose);
        let within = |c: usize, last: usize| {
            // Steps toward the goal count as "ahead" whichever way the teach sequence runs.
            let (ahead, back) = if goal_frame >= last {
                (c >= last, last - c.min(last))
            } else {
                (c <= last, c.saturating_sub(last))
            };
            let gap = c.abs_diff(last);
            if ahead {
                gap <= WINDOW_AHEAD
            } else {
                back <= WINDOW_BACK
            }
        };
        let nearest = match self.localised {
            Some(last) => candidates
                .iter()
                .map(|&c| c as usize)
                .find(|&c| within(c, last))
                .unwrap_or(last),
            None => *candidates.first()? as usize,
        };
        self.localised = Some(nearest);
        let subgoal = match nearest.cmp(&goal_frame) {
            std::cmp::Ordering::Less => nearest + 1,
            std::cmp::Ordering::Greater => nearest - 1,
            std::cmp::Ordering::Equal => nearest,
        }
        .min(frames - 1);
        let query = mnav_sim::oracle::View {
            frame: &self.view.frame,
            pose: observation.pose,
            camera,
        };
        let map_view = mnav_sim::oracle::View {
            frame: &self.view.nav.recording.frames[subgoal],
            pose: self.view.nav.recording.poses[subgoal],
            camera,
        };
        let exact = mnav_sim::oracle::oracle_matches(&query, &map_view, config.match_stride);
        let index = observation.step as u64 + 3_000_000;
        let matches = config.noise.matches(exact, camera.width, camera.height, index);
        let (query_points, _) = config.noise.pointmap(&self.view.frame, &camera, index);
        let map_points = &self.view.nav.recording.run.pointmaps[subgoal];
        // Floor-plane points (x right, z forward) of the subgoal view and of the current one.
        let pairs: Vec<(Point2<f32>, Point2<f32>)> = matches
            .iter()
            .filter_map(|(q, m)| {
                let q = query_points.get(*q)?;
                let m = map_points.get(*m)?;
                Some((Point2::new(m[0], m[2]), Point2::new(q[0], q[2])))
            })
            .collect();
        rigid_fit_2d(&pairs).map(|motion| [motion.translation.x, motion.translation.y])
    }
}

/// The least-squares rigid motion with `to ≈ motion · from` (2-D Kabsch); `None` with fewer than
/// three pairs.
pub fn rigid_fit_2d(pairs: &[(Point2<f32>, Point2<f32>)]) -> Option<Isometry2<f32>> {
    if pairs.len() < 3 {
        return None;
    }
    let n = pairs.len() as f32;
    let (sum_from, sum_to) = pairs.iter().fold(
        (Vector2::zeros(), Vector2::zeros()),
        |(f, t): (Vector2<f32>, Vector2<f32>), (a, b)| (f + a.coords, t + b.coords),
    );
    let (mean_from, mean_to) = (sum_from / n, sum_to / n);
    let (mut sxx, mut sxy, mut syx, mut syy) = (0f32, 0f32, 0f32, 0f32);
    for (f, t) in pairs {
        let (a, b) = (f.coords - mean_from, t.coords - mean_to);
        sxx += a.x * b.x;
        sxy += a.x * b.y;
        syx += a.y * b.x;
        syy += a.y * b.y;
    }
    let theta = (sxy - syx).atan2(sxx + syy);
    let rotation = Rotation2::new(theta);
    let translation = mean_to - rotation * mean_from;
    Some(Isometry2::new(translation, theta))
}

impl Controller for ImageRelativeController<'_> {
    fn name(&self) -> &str {
        "image-relative"
    }

    fn act(&mut self, observation: &Observation) -> Velocity {
        let (linear, angular) = match self.subgoal_offset(observation) {
            // Camera x is right: a subgoal to the left has negative x; positive angular turns left.
            Some([x, z]) => self.search.follow(self.steering.command((-x).atan2(z), z > 0.0)),
            None => self.search.step(),
        };
        observation.per_step(linear, angular)
    }
}

impl std::fmt::Debug for ImageRelativeController<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ImageRelativeController")
            .field("localised", &self.localised)
            .finish_non_exhaustive()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rigid_fit_recovers_a_motion() {
        let (theta, t) = (0.4f32, [1.5f32, -0.7f32]);
        let (c, s) = (theta.cos(), theta.sin());
        let pairs: Vec<(Point2<f32>, Point2<f32>)> = [[0.0, 1.0], [2.0, 3.0], [-1.0, 4.0], [0.5, 0.2]]
            .iter()
            .map(|p| {
                let to = [c * p[0] - s * p[1] + t[0], s * p[0] + c * p[1] + t[1]];
                (Point2::new(p[0], p[1]), Point2::new(to[0], to[1]))
            })
            .collect();
        let motion = rigid_fit_2d(&pairs).unwrap();
        assert!((motion.rotation.angle() - theta).abs() < 1e-5);
        let got_t = motion.translation;
        assert!((got_t.x - t[0]).abs() < 1e-4 && (got_t.y - t[1]).abs() < 1e-4);
        assert!(rigid_fit_2d(&pairs[..2]).is_none());
    }
}
