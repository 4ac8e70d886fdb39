//! Where the robot is on an RGB-D map between frames: the temporal window of the published
//! pipeline (the map frames around the one that matched best last time; while lost, the frames
//! whose features agree on a pose with the view's, the whole map searched), and the view's tracked
//! pose in that frame's camera.
//!
//! The pose is what lets a view be matched with map frames it sees from the other way — features
//! do not match a room seen from its far end, but depth does once the pose is roughly known
//! ([`mnav_rgbd::RgbdMatcher::match_from_pose`]). Each view's pose is predicted from the last one
//! by visual odometry (the view matched with the previous view), and [`FramePoses`] carries it
//! from the tracked map frame to its neighbours.

use mnav_core::{PairMatches, Pixel};
use mnav_rgbd::pose::{PointPair, fit_rigid};
use mnav_rgbd::{PairMatch, PreparedImage, RgbdMatcher};
use nalgebra::Isometry3;

/// Map frames matched per view (the published pipeline's 2 × radius 4).
pub const SUBMAP: usize = 8;
/// A map frame with at least this many matches localises the view.
pub const MIN_MATCHES: usize = 50;
/// Views in a row without enough matches before the robot counts as lost.
pub const LOST_AFTER: u32 = 3;
/// Feature inliers a map frame needs to localise a lost robot: no tracked pose backs the match
/// then, and chance poses between unrelated views reached 12 on the simulator's houses (true
/// relocalisations had 30–80).
pub const RELOCALISE_INLIERS: usize = 25;
/// A feature match with fewer than [`RELOCALISE_INLIERS`] inliers whose pose lies further than
/// this (metres, or radians of rotation) from where the tracked pose puts the view is a chance
/// pose, not a correction: house 10014's Reverse, 2026-12-24, matched a map frame by 11 inliers
/// at a pose 4.3 m and 180° from the track, and the robot followed it to a goal 1.8 m away.
pub const TRACK_GATE_METRES: f32 = 0.5;
pub const TRACK_GATE_RADIANS: f32 = 0.5;
/// ... for map frames at most this many frames from the tracked one: further on, the guess comes
/// through a chain of placements whose drift can pass the gate (house 10021's loop closure, 48
/// frames on, was gated away when every frame was, 2026-12-24).
pub const TRACK_GATE_FRAMES: u32 = SUBMAP as u32;
/// Points ahead of a camera (metres) whose distance between two cameras ranks how much they see
/// in common ([`FramePoses::nearest`]).
const LOOK_AT: [f32; 2] = [1.0, 2.5];

/// The map frames' camera poses relative to each other, from the teach run's matched pairs: each
/// frame placed from the nearest earlier frame it matched (its pose fitted to the pair's dense
/// matches lifted with both depths). Frames that matched no earlier frame start a new piece; poses
/// are known only within a piece.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FramePoses {
    /// Per frame: its piece (the index of the piece's first frame) and the piece-first camera from
    /// the frame's camera.
    poses: Vec<(u32, Isometry3<f32>)>,
}

/// Pair matches fewer than this do not place a frame (the localiser's own bar).
const MIN_PLACING_MATCHES: usize = MIN_MATCHES;

impl FramePoses {
    pub fn from_pairs(frames: &[PreparedImage], pairs: &[PairMatches]) -> Self {
        let mut poses: Vec<(u32, Isometry3<f32>)> = Vec::with_capacity(frames.len());
        for b in 0..frames.len() as u32 {
            // The nearest earlier frame whose pair with this one fits a pose.
            let placed = pairs
                .iter()
                .filter_map(|p| match (p.frame_a, p.frame_b) {
                    (a, fb) if fb == b && a < b => Some((a, p, false)),
                    (fa, a) if fa == b && a < b => Some((a, p, true)),
                    _ => None,
                })
                .filter(|(_, p, _)| p.matches.len() >= MIN_PLACING_MATCHES)
                .max_by_key(|(a, _, _)| *a)
                .and_then(|(a, p, reversed)| {
                    let (first, second) = (&frames[p.frame_a as usize], &frames[p.frame_b as usize]);
                    let lifted: Vec<PointPair> = p
                        .matches
                        .iter()
                        .filter_map(|&(pa, pb): &(Pixel, Pixel)| {
                            Some(PointPair {
                                first: first.image.point_at(pa)?,
                                second: second.image.point_at(pb)?,
                            })
                        })
                        .collect();
                    let b_from_a = fit_rigid(&lifted)?;
                    // The pair matched `frame_a` → `frame_b`: its pose takes a's camera to b's.
                    let b_from_a = if reversed { b_from_a.inverse() } else { b_from_a };
                    let (piece, piece_from_a) = poses[a as usize];
                    Some((piece, piece_from_a * b_from_a.inverse()))
                });
            poses.push(placed.unwrap_or((b, Isometry3::identity())));
        }
        Self { poses }
    }

    /// The camera of map frame `to` from that of `from` (`None` across pieces).
    pub fn relative(&self, to: u32, from: u32) -> Option<Isometry3<f32>> {
        let (piece_to, to_pose) = self.poses.get(to as usize)?;
        let (piece_from, from_pose) = self.poses.get(from as usize)?;
        (piece_to == piece_from).then(|| to_pose.inverse() * from_pose)
    }

    /// The `count` map frames whose views overlap most with a camera at `pose` in frame `last`'s
    /// camera (frame `last`'s piece only): ranked by how far apart the two cameras' points
    /// [`LOOK_AT`] ahead lie — the same way from nearby first, then views facing it, and views
    /// facing away last.
    pub fn nearest(&self, last: u32, pose: &Isometry3<f32>, count: usize) -> Vec<u32> {
        let mut ranked: Vec<(f32, u32)> = (0..self.poses.len() as u32)
            .filter_map(|c| Some((overlap_distance(&(self.relative(c, last)? * pose)), c)))
            .collect();
        ranked.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        ranked.into_iter().take(count).map(|(_, c)| c).collect()
    }

    pub fn len(&self) -> usize {
        self.poses.len()
    }

    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }
}

/// How far apart (metres, summed) the points [`LOOK_AT`] ahead of two cameras lie, for a camera
/// at `pose` in the other's frame: small for views that see the same things.
pub(crate) fn overlap_distance(pose: &Isometry3<f32>) -> f32 {
    LOOK_AT
        .iter()
        .map(|&d| {
            let ahead = nalgebra::Point3::new(0.0, 0.0, d);
            (pose * ahead - ahead).norm()
        })
        .sum()
}

/// Whether `pair`, a view matched with a map frame `frames_apart` frames from the tracked one where
/// the tracked pose says the view lies at `guess` (the frame's camera from the view's), is a weak
/// feature match that contradicts the track (see [`TRACK_GATE_METRES`]). Refusals, matches from
/// the tracked pose and frames beyond [`TRACK_GATE_FRAMES`] never do.
pub fn contradicts_track(pair: &PairMatch, guess: &Isometry3<f32>, frames_apart: u32) -> bool {
    if frames_apart > TRACK_GATE_FRAMES {
        return false;
    }
    match pair {
        PairMatch::Matched {
            feature_inliers,
            second_from_first,
            ..
        } if (1..RELOCALISE_INLIERS).contains(feature_inliers) => {
            let gap = guess.inverse() * second_from_first;
            gap.translation.vector.norm() > TRACK_GATE_METRES || gap.rotation.angle() > TRACK_GATE_RADIANS
        }
        _ => false,
    }
}

/// One map frame's match with the view.
#[derive(Debug, Clone)]
pub struct FrameMatch {
    pub frame: u32,
    pub pair: PairMatch,
}

/// Where the robot was last localised: the temporal window of the published pipeline, and the
/// last view's pose in the tracked frame's camera.
#[derive(Clone, Default)]
pub struct Tracker {
    /// The map frame that matched best, while localised.
    last: Option<u32>,
    /// Views in a row without a map frame of [`MIN_MATCHES`].
    misses: u32,
    /// The last view (visual odometry starts from it).
    previous: Option<PreparedImage>,
    /// While localised: the tracked map frame's camera from the last view's.
    pose: Option<Isometry3<f32>>,
}

impl Tracker {
    /// A tracker localised at map frame `frame` with the next view's pose `pose` in its camera (no
    /// previous view: the pose is the prediction).
    pub fn at(frame: u32, pose: Isometry3<f32>) -> Self {
        Self {
            last: Some(frame),
            pose: Some(pose),
            ..Self::default()
        }
    }

    /// Whether the robot is lost (never localised, or [`LOST_AFTER`] views without a match).
    pub fn is_lost(&self) -> bool {
        self.last.is_none()
    }

    /// The map frame of the last localisation.
    pub fn last(&self) -> Option<u32> {
        self.last
    }

    /// The last view's pose in the tracked map frame's camera, while it is known.
    pub fn pose(&self) -> Option<Isometry3<f32>> {
        self.pose
    }

    /// The map frames to match a view at `predicted` (its pose in the tracked frame's camera)
    /// with: those whose views overlap it most by `poses`, in map order; without a prediction the
    /// window of [`Self::submap`]. `None` while lost: then the map is searched whole
    /// ([`relocalisation_candidates`]).
    pub fn candidates(&self, poses: &FramePoses, predicted: Option<&Isometry3<f32>>) -> Option<Vec<u32>> {
        let n = poses.len();
        let window = self.submap(n)?;
        Some(match (self.last, predicted) {
            (Some(last), Some(pose)) if n > SUBMAP => {
                let mut near = poses.nearest(last, pose, SUBMAP);
                // A piece smaller than the submap: the window fills it.
                for c in window {
                    if near.len() < SUBMAP && !near.contains(&c) {
                        near.push(c);
                    }
                }
                near.sort_unstable();
                near
            }
            _ => window,
        })
    }

    /// The window of map frames around the last localisation, in a map of `frames` (`None` while
    /// lost).
    pub fn submap(&self, frames: usize) -> Option<Vec<u32>> {
        let n = frames as u32;
        let k = SUBMAP as u32;
        let last = self.last?;
        Some(if n <= k {
            (0..n).collect()
        } else {
            let lo = last.saturating_sub(k / 2 - 1).min(n - k);
            (lo..lo + k).collect()
        })
    }

    /// The view's predicted pose in the tracked map frame's camera: the last pose moved by the
    /// view's motion from the previous view (matched by features, or from no motion by depth);
    /// the last pose itself when that fails too. `None` while lost.
    pub fn predict(&self, matcher: &RgbdMatcher, view: &PreparedImage) -> Option<Isometry3<f32>> {
        let pose = self.pose?;
        let Some(previous) = &self.previous else {
            return Some(pose);
        };
        let mut odometry = matcher.match_pair(view, previous);
        if odometry.refusal().is_some() {
            odometry = matcher.match_from_pose(view, previous, &Isometry3::identity());
        }
        Some(match odometry.second_from_first() {
            Some(previous_from_view) => pose * previous_from_view,
            None => pose,
        })
    }

    /// Where a tracked view would lie in map frame `frame`'s camera, from its `predicted` pose.
    pub fn guess(
        &self,
        poses: &FramePoses,
        predicted: &Isometry3<f32>,
        frame: u32,
    ) -> Option<Isometry3<f32>> {
        let last = self.last?;
        Some(poses.relative(frame, last)? * predicted)
    }

    /// Follows the map frame with the most matches among `matched`, if it has enough, and keeps
    /// `view` (with its pose there) for the next prediction; frames matched by features come
    /// before frames matched from the tracked pose, and a lost robot needs
    /// [`RELOCALISE_INLIERS`]. Without one the `predicted` pose is kept until the robot is lost.
    pub fn update(
        &mut self,
        matched: &[FrameMatch],
        predicted: Option<Isometry3<f32>>,
        view: Option<PreparedImage>,
    ) {
        let lost = self.last.is_none();
        let inliers = |m: &FrameMatch| match m.pair {
            PairMatch::Matched { feature_inliers, .. } => feature_inliers,
            PairMatch::Refused(_) => 0,
        };
        let best = matched
            .iter()
            .filter(|m| m.pair.matches().len() >= MIN_MATCHES)
            .filter(|m| !lost || inliers(m) >= RELOCALISE_INLIERS)
            .max_by_key(|m| (inliers(m) > 0, m.pair.matches().len(), std::cmp::Reverse(m.frame)));
        match best {
            Some(m) => {
                self.last = Some(m.frame);
                self.pose = m.pair.second_from_first();
                self.misses = 0;
            }
            None => {
                self.misses += 1;
                self.pose = predicted;
                if self.misses >= LOST_AFTER {
                    self.last = None;
                    self.pose = None;
                }
            }
        }
        self.previous = view;
    }
}

impl std::fmt::Debug for Tracker {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tracker")
            .field("last", &self.last)
            .field("misses", &self.misses)
            .field("pose", &self.pose)
            .finish_non_exhaustive()
    }
}

/// The map frames a lost view is matched with, from each frame's feature inliers with it
/// (`(frame, inliers)`, [`mnav_rgbd::RgbdMatcher::feature_pose`]): the [`SUBMAP`] with the most,
/// of those with the [`RELOCALISE_INLIERS`] a relocalisation needs, in map order. A spread of map
/// frames instead (every `n / 8`-th, shifting each view) rarely held the one frame a view facing
/// back along the route shares (Reverse: the robot turning at the route's end), and the robot
/// searched for hundreds of steps.
pub fn relocalisation_candidates(inliers: impl IntoIterator<Item = (u32, usize)>) -> Vec<u32> {
    let mut ranked: Vec<(u32, usize)> = inliers
        .into_iter()
        .filter(|&(_, n)| n >= RELOCALISE_INLIERS)
        .collect();
    ranked.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
    let mut best: Vec<u32> = ranked.into_iter().take(SUBMAP).map(|(frame, _)| frame).collect();
    best.sort_unstable();
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Ten frames a metre apart along the camera's axis, facing along it.
    fn corridor() -> FramePoses {
        FramePoses {
            poses: (0..10)
                .map(|i| (0, Isometry3::translation(0.0, 0.0, i as f32)))
                .collect(),
        }
    }

    #[test]
    fn frames_that_see_the_same_way_from_nearby_come_first_then_those_facing_the_view() {
        let poses = corridor();
        assert_eq!(poses.relative(7, 5), Some(Isometry3::translation(0.0, 0.0, -2.0)));
        // At frame 5, looking its way.
        let mut near = poses.nearest(5, &Isometry3::identity(), 3);
        near.sort_unstable();
        assert_eq!(near, vec![4, 5, 6]);
        // At frame 5 turned round: the frames behind it look back at it; those ahead look away.
        let turned = Isometry3::rotation(nalgebra::Vector3::new(0.0, std::f32::consts::PI, 0.0));
        let mut near = poses.nearest(5, &turned, 4);
        near.sort_unstable();
        assert_eq!(near, vec![0, 1, 2, 3]);
        // Another piece is never ranked.
        let mut split = corridor();
        split.poses[9].0 = 9;
        assert!(!split.nearest(5, &Isometry3::identity(), 10).contains(&9));
        assert_eq!(split.relative(9, 5), None);
    }

    #[test]
    fn a_tracked_view_is_matched_with_the_frames_it_overlaps_a_lost_one_with_the_best_of_the_map() {
        let poses = corridor();
        let mut t = Tracker::default();
        assert_eq!(
            t.candidates(&poses, None),
            None,
            "lost: the caller searches the map"
        );
        let long = FramePoses {
            poses: (0..30)
                .map(|i| (0, Isometry3::translation(0.0, 0.0, i as f32)))
                .collect(),
        };
        t.update(&matched(&[(20, 100)]), None, None);
        let turned = Isometry3::rotation(nalgebra::Vector3::new(0.0, std::f32::consts::PI, 0.0));
        let candidates = t.candidates(&long, Some(&turned)).unwrap();
        assert_eq!(candidates.len(), SUBMAP);
        // Those behind it look back at it (a few metres back most); none ahead looks its way.
        assert!(candidates.iter().all(|&c| c <= 20), "{candidates:?}");
        assert!((15..=18).all(|c| candidates.contains(&c)), "{candidates:?}");
        assert_eq!(t.candidates(&long, None), t.submap(30));
        // Lost: the frames whose features agree most on a pose, if they agree enough.
        let r = RELOCALISE_INLIERS;
        let inliers = (0..30).map(|c| (c, if c % 3 == 0 { r + c as usize } else { r - 1 }));
        assert_eq!(
            relocalisation_candidates(inliers),
            vec![6, 9, 12, 15, 18, 21, 24, 27]
        );
        assert!(relocalisation_candidates([(0, r - 1), (1, 0)]).is_empty());
        assert_eq!(relocalisation_candidates([(5, r), (2, r)]), vec![2, 5]);
    }

    #[test]
    fn a_few_feature_inliers_far_from_the_track_contradict_it_and_nothing_else_does() {
        let guess = Isometry3::translation(0.2, 0.0, 1.5);
        let at = |pose: Isometry3<f32>, feature_inliers: usize| PairMatch::Matched {
            second_from_first: pose,
            feature_inliers,
            matches: vec![(Pixel::new(0, 0), Pixel::new(0, 0)); 500],
        };
        let turned = |angle: f32| guess * Isometry3::rotation(nalgebra::Vector3::y() * angle);
        // House 10014's chance pose: 11 inliers, 4.3 m and half a turn from the track.
        let chance = Isometry3::new(
            nalgebra::Vector3::new(-3.0, 0.0, -1.5),
            nalgebra::Vector3::y() * std::f32::consts::PI,
        );
        assert!(contradicts_track(&at(chance, 11), &guess, 5));
        // Just beyond either gate, with as many inliers as a weak match can have.
        let beyond = guess * Isometry3::translation(TRACK_GATE_METRES + 0.01, 0.0, 0.0);
        assert!(contradicts_track(&at(beyond, RELOCALISE_INLIERS - 1), &guess, 0));
        assert!(contradicts_track(
            &at(turned(TRACK_GATE_RADIANS + 0.01), 1),
            &guess,
            TRACK_GATE_FRAMES
        ));
        // Within the gates: a correction of the track's drift.
        let within = guess * Isometry3::translation(TRACK_GATE_METRES - 0.01, 0.0, 0.0);
        assert!(!contradicts_track(&at(within, 11), &guess, 1));
        assert!(!contradicts_track(
            &at(turned(TRACK_GATE_RADIANS - 0.01), 11),
            &guess,
            1
        ));
        // Enough inliers to relocalise a lost robot overrule the track.
        assert!(!contradicts_track(&at(chance, RELOCALISE_INLIERS), &guess, 1));
        // Matched from the tracked pose (no feature inliers), or refused: nothing to contradict.
        assert!(!contradicts_track(&at(chance, 0), &guess, 1));
        assert!(!contradicts_track(
            &PairMatch::Refused(mnav_rgbd::Refusal::PoseInliers { needed: 10 }),
            &guess,
            1
        ));
        // A frame far along the map (a loop closure): its guess has drifted through the chain.
        assert!(!contradicts_track(&at(chance, 11), &guess, TRACK_GATE_FRAMES + 1));
    }

    fn matched(counts: &[(u32, usize)]) -> Vec<FrameMatch> {
        counts
            .iter()
            .map(|&(frame, n)| FrameMatch {
                frame,
                pair: PairMatch::Matched {
                    second_from_first: Isometry3::translation(frame as f32, 0.0, 0.0),
                    feature_inliers: n.min(RELOCALISE_INLIERS),
                    matches: vec![(Pixel::new(0, 0), Pixel::new(0, 0)); n],
                },
            })
            .collect()
    }

    #[test]
    fn the_window_follows_the_best_matched_frame() {
        let mut t = Tracker::default();
        assert!(t.is_lost());
        t.update(&matched(&[(3, 10), (20, 80), (21, 60)]), None, None);
        assert_eq!(t.last(), Some(20));
        assert_eq!(t.pose(), Some(Isometry3::translation(20.0, 0.0, 0.0)));
        assert_eq!(t.submap(64), Some((17..25).collect::<Vec<_>>()));
        // Near the ends the window stays inside the map.
        t.update(&matched(&[(1, 200)]), None, None);
        assert_eq!(t.submap(64), Some((0..8).collect::<Vec<_>>()));
        t.update(&matched(&[(63, 200)]), None, None);
        assert_eq!(t.submap(64), Some((56..64).collect::<Vec<_>>()));
        // Small maps are matched whole.
        assert_eq!(t.submap(5), Some(vec![0, 1, 2, 3, 4]));
    }

    #[test]
    fn a_few_misses_keep_the_predicted_pose_then_the_robot_is_lost_and_searches_the_whole_map() {
        let mut t = Tracker::default();
        t.update(&matched(&[(30, 100)]), None, None);
        let predicted = Isometry3::translation(0.0, 0.0, 0.5);
        for _ in 0..LOST_AFTER - 1 {
            t.update(&matched(&[(30, 10)]), Some(predicted), None);
            assert_eq!(t.last(), Some(30), "still localised");
            assert_eq!(t.pose(), Some(predicted), "dead reckoning");
        }
        t.update(&matched(&[(30, 10)]), Some(predicted), None);
        assert!(t.is_lost() && t.pose().is_none());
        // Lost, a match needs the relocalisation's inliers.
        let mut weak = matched(&[(12, 500)]);
        if let PairMatch::Matched { feature_inliers, .. } = &mut weak[0].pair {
            *feature_inliers = RELOCALISE_INLIERS - 1;
        }
        let mut probe = t.clone();
        probe.update(&weak, None, None);
        assert!(probe.is_lost());
        // Tracked, features win over a tracked pose's larger count.
        let mut tracked = Tracker::default();
        tracked.update(&matched(&[(3, 100)]), None, None);
        let mut both = matched(&[(4, 60), (5, 900)]);
        if let PairMatch::Matched { feature_inliers, .. } = &mut both[1].pair {
            *feature_inliers = 0;
        }
        tracked.update(&both, None, None);
        assert_eq!(tracked.last(), Some(4));
        // While lost there is no window: the whole map is searched.
        assert_eq!(t.submap(64), None);
    }
}
