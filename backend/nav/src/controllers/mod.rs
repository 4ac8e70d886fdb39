//! Controllers that drive a simulated episode ([`mnav_sim::episode::Controller`]) from what the
//! robot's camera sees: the learnt PixelReact / ObjectReact networks, the analytic and
//! image-relative baselines, the labels, and the stall recovery on top of any of them. Made by
//! [`crate::Method::controller`].

mod analytic;
mod image_relative;
mod labels;
mod learnt;
mod recovery;
mod steering;

pub use analytic::AnalyticController;
pub use image_relative::{ImageRelativeController, rigid_fit_2d};
pub use labels::LabelController;
pub use learnt::{DriveRecord, LearntController};
pub use recovery::{Recovering, with_recovery};
pub use steering::{BearingSteering, lowest_cost_bearing};

use crate::NavError;
use crate::rgbd::{RgbdMap, Tracker};
use mnav_sim::navigation::{CostedView, NavigationMap};
use mnav_sim::render::{Frame, Pose2, Renderer};
use mnav_sim::scene::Scene;

/// How an episode's views are localised on its map.
#[derive(Debug, Clone, Copy, Default)]
pub enum ViewMatching<'a> {
    /// The simulator's oracle: exact matches with the map frames nearest the true pose.
    #[default]
    Oracle,
    /// The RGB-D matcher on the rendered colour and depth, within a temporal window.
    Rgbd(&'a RgbdMap),
}

impl ViewMatching<'_> {
    /// Whose costmaps a controller driving with this matching reads.
    pub fn costmap_source(&self) -> crate::weights::CostmapSource {
        match self {
            ViewMatching::Oracle => crate::weights::CostmapSource::Oracle,
            ViewMatching::Rgbd(_) => crate::weights::CostmapSource::Rgbd,
        }
    }
}

/// What a controller sees in a simulated episode: the view rendered at the true pose (the robot's
/// camera), and its costs on the episode's map.
pub struct EpisodeView<'a> {
    pub scene: &'a Scene,
    pub nav: &'a NavigationMap,
    matching: ViewMatching<'a>,
    tracker: Tracker,
    renderer: Renderer,
    /// The last view rendered.
    pub frame: Frame,
}

impl<'a> EpisodeView<'a> {
    pub fn new(scene: &'a Scene, nav: &'a NavigationMap, matching: ViewMatching<'a>) -> Self {
        Self {
            scene,
            nav,
            matching,
            tracker: Tracker::default(),
            renderer: Renderer::new(),
            frame: Frame::default(),
        }
    }

    /// Renders the view at `pose` into [`Self::frame`].
    pub fn render(&mut self, pose: &Pose2) {
        let camera = self.nav.config().camera;
        self.renderer.render(self.scene, &camera, pose, &mut self.frame);
    }

    /// Renders the view at `pose` and costs it; `index` seeds the oracle's noise of this view.
    pub fn observe(&mut self, pose: &Pose2, index: u64) -> Result<CostedView, NavError> {
        match self.matching {
            ViewMatching::Oracle => {
                Ok(self
                    .nav
                    .observe(self.scene, &mut self.renderer, &mut self.frame, pose, index)?)
            }
            ViewMatching::Rgbd(map) => {
                self.render(pose);
                map.costmap(self.nav, &mut self.tracker, &self.frame, &mnav_core::CpuMinPlus)
            }
        }
    }
}

impl std::fmt::Debug for EpisodeView<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EpisodeView")
            .field("scene", &self.scene.name)
            .finish_non_exhaustive()
    }
}

/// Turn applied (radians per step) while the view cannot be costed (nothing matched), to look around.
pub const SEARCH_TURN: f32 = 0.1;

/// The turn in place while the view cannot be costed: [`SEARCH_TURN`] the way the robot last
/// turned (left at first). A fixed direction undid each turn a controller began toward a view it
/// then could not cost, and the robot rocked on the spot (Reverse in house 10008 with the RGB-D
/// matcher: 270 steps between a plain wall and the view beside it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SearchTurn {
    left: bool,
}

impl Default for SearchTurn {
    fn default() -> Self {
        Self { left: true }
    }
}

impl SearchTurn {
    /// The turn (radians per step, positive left).
    pub fn angular(&self) -> f32 {
        if self.left { SEARCH_TURN } else { -SEARCH_TURN }
    }

    /// Follows a commanded `(linear, angular)` step: its turn's direction is the next search's (a
    /// straight command keeps the last). Returns the command.
    pub fn follow(&mut self, (linear, angular): (f32, f32)) -> (f32, f32) {
        if angular > 0.0 {
            self.left = true;
        } else if angular < 0.0 {
            self.left = false;
        }
        (linear, angular)
    }

    /// The search step: no forward motion, [`Self::angular`].
    pub fn step(&self) -> (f32, f32) {
        (0.0, self.angular())
    }
}

#[cfg(test)]
mod search_tests {
    use super::*;

    #[test]
    fn the_search_turns_the_way_the_robot_last_turned() {
        let mut search = SearchTurn::default();
        assert_eq!(search.step(), (0.0, SEARCH_TURN));
        assert_eq!(search.follow((0.1, -0.2)), (0.1, -0.2));
        assert_eq!(search.step(), (0.0, -SEARCH_TURN));
        search.follow((0.2, 0.0));
        assert_eq!(
            search.step(),
            (0.0, -SEARCH_TURN),
            "a straight step keeps the direction"
        );
        search.follow((0.0, 0.05));
        assert_eq!(search.step(), (0.0, SEARCH_TURN));
        search.follow((0.0, f32::NAN));
        assert_eq!(search.step(), (0.0, SEARCH_TURN));
    }
}
