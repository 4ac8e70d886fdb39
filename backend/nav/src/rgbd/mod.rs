//! The RGB-D matcher ([`mnav_rgbd`]) in the agent: an episode's map built from its rendered
//! keyframes' colour and depth, and each view localised by matching it with a submap around the
//! last estimate — no geometry from the simulator's oracle. (The simulator still chooses the goal
//! region from the operator's goal, as a click would, and judges success.)
//!
//! Localisation keeps a tracked pose ([`Tracker`]): the view's pose in the map frame that matched
//! best last time, predicted by visual odometry, picks the [`SUBMAP`] map frames it should overlap
//! most (the window around that frame while the pose is unknown); each is matched by features or,
//! where features fail (a room seen from its other end), from the tracked pose. After
//! [`LOST_AFTER`] frames without enough matches the robot is lost and relocalises over the whole
//! map: every frame tried by features, the best [`SUBMAP`] matched ([`relocalisation_candidates`]).

use std::time::Instant;

use mnav_core::{
    Matcher, MinPlusBackend, NodeCosts, PairMatches, PixelMap, Pointmap, Query, QueryCostmap,
    ReferenceMatches, TeachRun, VerifyOptions,
};
use mnav_protocol::StageSeconds;
use mnav_rgbd::{Intrinsics, PreparedImage, RgbdError, RgbdImage, RgbdMatcher};
use mnav_sim::episode::EpisodeSetup;
use mnav_sim::navigation::{CostedView, NavigationError, NavigationMap};
use mnav_sim::render::{CameraSpec, Frame, Pose2, relative_camera_pose};
use mnav_sim::scene::Scene;
use mnav_sim::teach::{TeachConfig, TeachRecording, goal_in_frame, render_keyframes};

use crate::NavError;
use crate::localiser::{Localised, Localiser, Sight};

mod tracker;
use tracker::overlap_distance;
pub use tracker::{
    FrameMatch, FramePoses, LOST_AFTER, MIN_MATCHES, RELOCALISE_INLIERS, SUBMAP, TRACK_GATE_FRAMES,
    TRACK_GATE_METRES, TRACK_GATE_RADIANS, Tracker, contradicts_track, relocalisation_candidates,
};

/// Which matcher builds a simulated episode's map and localises its views.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum EpisodeMatcher {
    /// The simulator's oracle: exact correspondences from the true geometry (with the noise
    /// preset), the map frames nearest the true pose.
    #[default]
    Oracle,
    /// The RGB-D matcher on the rendered colour and depth, localising with its tracker.
    Rgbd,
}

impl EpisodeMatcher {
    pub fn name(self) -> &'static str {
        match self {
            EpisodeMatcher::Oracle => "oracle",
            EpisodeMatcher::Rgbd => "rgbd",
        }
    }

    /// The episode's map, built by this matcher.
    pub fn build(
        self,
        scene: &Scene,
        setup: &EpisodeSetup,
        config: &TeachConfig,
    ) -> Result<EpisodeMap, NavError> {
        Ok(match self {
            EpisodeMatcher::Oracle => EpisodeMap {
                nav: NavigationMap::build(scene, setup, config)?,
                rgbd: None,
            },
            EpisodeMatcher::Rgbd => {
                let (nav, rgbd) = RgbdMap::build_episode(scene, setup, config, RgbdMatcher::default())?;
                EpisodeMap {
                    nav,
                    rgbd: Some(rgbd),
                }
            }
        })
    }
}

/// A simulated episode's map and what its matcher keeps to localise on it.
#[derive(Debug)]
pub struct EpisodeMap {
    pub nav: NavigationMap,
    /// The map frames' features (the RGB-D matcher); `None` for the oracle.
    pub rgbd: Option<RgbdMap>,
}

impl EpisodeMap {
    /// Localises over the `frames` map frames nearest the robot (the oracle's submap; the RGB-D
    /// matcher's window is [`SUBMAP`]).
    pub fn with_submap(self, frames: usize) -> Self {
        Self {
            nav: self.nav.with_submap(frames),
            ..self
        }
    }
}

/// The simulator camera's intrinsics in the convention of ROS and OpenCV (pixel centres at
/// integers, so the principal point is half a pixel less than the simulator's).
pub fn sim_intrinsics(camera: &CameraSpec) -> Result<Intrinsics, RgbdError> {
    let [cx, cy] = camera.principal_point();
    Intrinsics::new(camera.focal(), camera.focal(), cx - 0.5, cy - 0.5)
}

/// A rendered frame as the RGB-D image its camera would send.
pub fn rgbd_image(frame: &Frame, camera: &CameraSpec) -> Result<RgbdImage, RgbdError> {
    RgbdImage::new(
        mnav_core::ImageSize::new(frame.width, frame.height),
        frame.rgb.clone(),
        frame.depth.clone(),
        sim_intrinsics(camera)?,
    )
}

/// A map's frames prepared for matching (features computed once, at map build).
#[derive(Debug)]
pub struct RgbdMap {
    matcher: RgbdMatcher,
    frames: Vec<PreparedImage>,
    poses: FramePoses,
}

impl RgbdMap {
    /// The map of prepared `frames`, placed relative to each other by the teach run's `pairs`.
    pub fn new(matcher: RgbdMatcher, frames: Vec<PreparedImage>, pairs: &[PairMatches]) -> Self {
        let poses = FramePoses::from_pairs(&frames, pairs);
        Self {
            matcher,
            frames,
            poses,
        }
    }

    pub fn poses(&self) -> &FramePoses {
        &self.poses
    }

    pub fn matcher(&self) -> &RgbdMatcher {
        &self.matcher
    }

    pub fn frames(&self) -> &[PreparedImage] {
        &self.frames
    }

    /// The episode's map from its rendered keyframes: pointmaps from depth, pairs (the window and
    /// the loop-closure candidates of `config`) matched by `matcher`, planned to the goal region
    /// of the episode's goal.
    pub fn build_episode(
        scene: &Scene,
        setup: &EpisodeSetup,
        config: &TeachConfig,
        matcher: RgbdMatcher,
    ) -> Result<(NavigationMap, RgbdMap), NavError> {
        let keys = &setup.teach_keyframes[..setup.map_frames.min(setup.teach_keyframes.len())];
        if keys.is_empty() {
            return Err(NavigationError::NoKeyframes.into());
        }
        let frames = render_keyframes(scene, keys, config, &mut |_, _| true).unwrap_or_default();
        let prepared = frames
            .iter()
            .map(|f| matcher.prepare(rgbd_image(f, &config.camera)?))
            .collect::<Result<Vec<_>, _>>()?;
        let run = teach_run(&matcher, &prepared, config, keys)?;
        let (goal, goal_instance) = match frames.last() {
            Some(last) => goal_in_frame(scene, last, frames.len() as u32 - 1),
            None => (None, None),
        };
        let recording = TeachRecording {
            poses: keys.to_vec(),
            frames,
            run,
            goal,
            goal_instance,
        };
        let map = RgbdMap::new(matcher, prepared, &recording.run.pairs);
        let nav = NavigationMap::from_recording(recording, setup, config)?;
        Ok((nav, map))
    }

    /// The costmap of `frame` (what the robot's camera sees) on `nav`, this map's navigation map,
    /// through the submap `tracker` chooses; the tracker then follows the best-matched frame.
    pub fn costmap(
        &self,
        nav: &NavigationMap,
        tracker: &mut Tracker,
        frame: &Frame,
        compute: &dyn MinPlusBackend,
    ) -> Result<CostedView, NavError> {
        let config = nav.config();
        let view = self.matcher.prepare(rgbd_image(frame, &config.camera)?)?;
        let planned = Planned {
            map: &nav.map,
            pointmaps: &nav.recording.run.pointmaps,
            costs: &nav.costs,
        };
        let verify = config.verify.then(VerifyOptions::default);
        let (result, pointmap, candidates) =
            self.localise(view, tracker, planned, verify.as_ref(), compute)?;
        Ok(CostedView {
            costmap: result.costmap,
            pointmap,
            reference_frame: result.reference_frame,
            candidates,
        })
    }

    /// The costmap of `frame` rendered at `pose` as a tracked robot would see it: the tracker placed
    /// at the map keyframe whose view overlaps most (by the keyframes' true poses) with the view's
    /// true pose there. For training data, where a state has no drive before it to track along;
    /// the matching itself is [`Self::costmap`]'s.
    pub fn costmap_at(
        &self,
        nav: &NavigationMap,
        frame: &Frame,
        pose: &Pose2,
        compute: &dyn MinPlusBackend,
    ) -> Result<CostedView, NavError> {
        let (nearest, in_nearest, _) = (0u32..)
            .zip(&nav.recording.poses)
            .map(|(i, key)| {
                let in_key = relative_camera_pose(key, pose);
                (i, in_key, overlap_distance(&in_key))
            })
            .min_by(|a, b| a.2.total_cmp(&b.2))
            .ok_or(NavigationError::NoKeyframes)?;
        let mut tracker = Tracker::at(nearest, in_nearest);
        self.costmap(nav, &mut tracker, frame, compute)
    }

    /// The costmap of a prepared view through the submap `tracker` chooses, the view's pointmap and
    /// the map frames it was matched with; the tracker then follows the best-matched frame. A map
    /// frame features do not match is matched from the view's tracked pose, when there is one.
    pub fn localise(
        &self,
        view: PreparedImage,
        tracker: &mut Tracker,
        planned: Planned,
        verify: Option<&VerifyOptions>,
        compute: &dyn MinPlusBackend,
    ) -> Result<(QueryCostmap, Pointmap, Vec<u32>), NavError> {
        let geometry = self.matcher.geometry(&view)?;
        let predicted = tracker.predict(&self.matcher, &view);
        // While lost every map frame is tried by features; the chosen ones keep what was found.
        let mut found = Vec::new();
        let candidates = match tracker.candidates(&self.poses, predicted.as_ref()) {
            Some(window) => window,
            None => {
                found = self
                    .frames
                    .iter()
                    .map(|frame| Some(self.matcher.feature_pose(&view, frame)))
                    .collect();
                let inliers = (0u32..).zip(&found).map(|(c, f)| {
                    let inliers = f.as_ref().and_then(|f| f.as_ref().ok());
                    (c, inliers.map_or(0, |(estimate, _)| estimate.inliers.len()))
                });
                relocalisation_candidates(inliers)
            }
        };
        let matched: Vec<FrameMatch> = candidates
            .iter()
            .map(|&c| {
                let frame = &self.frames[c as usize];
                let mut pair = match found.get_mut(c as usize).and_then(Option::take) {
                    Some(features) => self.matcher.match_from_features(&view, frame, features),
                    None => self.matcher.match_pair(&view, frame),
                };
                // Refused by features, or matched by a few at a pose the track contradicts.
                // (A guess needs a tracked frame, so `last` is there whenever `guess` is.)
                if let Some(last) = tracker.last()
                    && let Some(guess) = predicted.and_then(|p| tracker.guess(&self.poses, &p, c))
                    && (pair.refusal().is_some() || contradicts_track(&pair, &guess, last.abs_diff(c)))
                {
                    pair = self.matcher.match_from_pose(&view, frame, &guess);
                }
                FrameMatch { frame: c, pair }
            })
            .collect();
        tracker.update(&matched, predicted, Some(view));
        let references = matched
            .into_iter()
            .map(|m| ReferenceMatches {
                frame: m.frame,
                matches: m.pair.into_matches(),
            })
            .collect();
        let (result, pointmap) = Query {
            pointmap: geometry.pointmap,
            references,
        }
        .costmap(planned.map, planned.pointmaps, planned.costs, verify, compute)?;
        Ok((result, pointmap, candidates))
    }
}

/// A map planned to a goal: the graph, its frames' pointmaps and the nodes' costs.
#[derive(Debug, Clone, Copy)]
pub struct Planned<'a> {
    pub map: &'a PixelMap,
    pub pointmaps: &'a [Pointmap],
    pub costs: &'a NodeCosts,
}

/// The RGB-D matcher localising a robot's camera frames (colour, registered depth, intrinsics)
/// on a map built from its recorded RGB-D frames.
pub struct RgbdLocaliser {
    map: PixelMap,
    costs: NodeCosts,
    pointmaps: Vec<Pointmap>,
    frames: RgbdMap,
    tracker: Tracker,
}

impl RgbdLocaliser {
    /// `pointmaps` are the map frames' (from their depth), `frames` their prepared images.
    pub fn new(map: PixelMap, costs: NodeCosts, pointmaps: Vec<Pointmap>, frames: RgbdMap) -> Self {
        Self {
            map,
            costs,
            pointmaps,
            frames,
            tracker: Tracker::default(),
        }
    }

    /// Where the robot was last localised (`None`: lost).
    pub fn tracker(&self) -> &Tracker {
        &self.tracker
    }
}

impl Localiser for RgbdLocaliser {
    fn localise(
        &mut self,
        sight: &Sight,
        compute: &dyn MinPlusBackend,
        timings: &mut StageSeconds,
    ) -> Result<Localised, NavError> {
        let camera = sight
            .image
            .ok_or(NavError::Sight("the RGB-D matcher localises camera images"))?;
        let depth = camera.depth.ok_or(NavError::Sight(
            "the RGB-D matcher needs the camera's depth (camera/depth/image_raw or \
             camera/aligned_depth_to_color/image_raw)",
        ))?;
        let [fx, fy, cx, cy] = camera.intrinsics.ok_or(NavError::Sight(
            "the RGB-D matcher needs the camera's intrinsics (camera/camera_info)",
        ))?;
        let t = Instant::now();
        let image = RgbdImage::new(
            mnav_core::ImageSize::new(camera.width, camera.height),
            camera.rgb.to_vec(),
            depth.metres().to_vec(),
            Intrinsics::new(fx as f32, fy as f32, cx as f32, cy as f32)?,
        )?;
        let view = self.frames.matcher().prepare(image)?;
        timings.insert("features".into(), t.elapsed().as_secs_f64());
        let t = Instant::now();
        let planned = Planned {
            map: &self.map,
            pointmaps: &self.pointmaps,
            costs: &self.costs,
        };
        let verify = VerifyOptions::default();
        let result = self
            .frames
            .localise(view, &mut self.tracker, planned, Some(&verify), compute);
        timings.insert("localise_and_costmap".into(), t.elapsed().as_secs_f64());
        let (result, pointmap, _) = result?;
        Ok(Localised {
            costmap: result.costmap,
            pointmap,
            reference: result.reference_frame,
            hfov: camera
                .hfov
                .unwrap_or_else(|| 2.0 * (f64::from(camera.width) / (2.0 * fx)).atan())
                as f32,
        })
    }

    fn reachable_nodes(&self) -> usize {
        self.costs.reachable_count()
    }

    fn costmap_source(&self) -> crate::weights::CostmapSource {
        crate::weights::CostmapSource::Rgbd
    }
}

impl std::fmt::Debug for RgbdLocaliser {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RgbdLocaliser")
            .field("frames", &self.frames.frames().len())
            .field("tracker", &self.tracker)
            .finish_non_exhaustive()
    }
}

/// The teach run of prepared keyframes: each one's pointmap from depth, and its matches with the
/// next `config.window` keyframes and with the loop-closure candidates (kept with enough matches).
pub fn teach_run(
    matcher: &RgbdMatcher,
    frames: &[PreparedImage],
    config: &TeachConfig,
    poses: &[mnav_sim::render::Pose2],
) -> Result<TeachRun, NavError> {
    let loops = config.loop_closure.candidates(poses, config.window);
    match_frames(
        matcher,
        frames,
        config.window,
        &loops,
        config.loop_closure.min_matches,
        Some(poses),
        &mut |_, _| true,
    )
    .map(|run| run.unwrap_or_default())
}

/// The teach run of prepared frames: pointmaps from depth, matches with the next `window` frames
/// and with the `loops` pairs (kept with at least `min_loop_matches`). With the frames'
/// `odometry` (level camera poses, in any one frame) a window pair the features refuse is matched
/// from the relative pose odometry gives it ([`RgbdMatcher::match_from_pose`], every refusal
/// kept). `progress(done, total)` follows the frames and pairs and cancels by returning `false`
/// (then `None`).
pub fn match_frames(
    matcher: &RgbdMatcher,
    frames: &[PreparedImage],
    window: usize,
    loops: &[(usize, usize)],
    min_loop_matches: usize,
    odometry: Option<&[Pose2]>,
    progress: &mut dyn FnMut(usize, usize) -> bool,
) -> Result<Option<TeachRun>, NavError> {
    let n = frames.len();
    let total = n + (0..n).map(|a| window.min(n - a - 1)).sum::<usize>() + loops.len();
    let mut done = 0;
    let mut pointmaps = Vec::with_capacity(frames.len());
    let mut confidences = Vec::with_capacity(frames.len());
    for frame in frames {
        let geometry = matcher.geometry(frame)?;
        pointmaps.push(geometry.pointmap);
        confidences.push(geometry.confidence);
        done += 1;
        if !progress(done, total) {
            return Ok(None);
        }
    }
    // In the window, a pair the features refuse (a view filled by one smooth surface, a turn in
    // place past an occluder) is matched from the poses odometry gives the two frames: without it
    // the teach run's graph splits there, and no frame before the split reaches the goal. Loop
    // pairs are not: odometry drifts over the route between them.
    let pair = |a: usize, b: usize, odometry: Option<&[Pose2]>| {
        let mut matched = matcher.match_pair(&frames[a], &frames[b]);
        if matched.refusal().is_some()
            && let Some(poses) = odometry
            && let (Some(pa), Some(pb)) = (poses.get(a), poses.get(b))
        {
            matched = matcher.match_from_pose(&frames[a], &frames[b], &relative_camera_pose(pb, pa));
        }
        PairMatches {
            frame_a: a as u32,
            frame_b: b as u32,
            matches: matched.into_matches(),
        }
    };
    let mut pairs = Vec::new();
    for a in 0..n {
        for b in a + 1..(a + 1 + window).min(n) {
            pairs.push(pair(a, b, odometry));
            done += 1;
            if !progress(done, total) {
                return Ok(None);
            }
        }
    }
    for &(a, b) in loops {
        let found = pair(a, b, None);
        if found.matches.len() >= min_loop_matches {
            pairs.push(found);
        }
        done += 1;
        if !progress(done, total) {
            return Ok(None);
        }
    }
    Ok(Some(TeachRun {
        pointmaps,
        confidences,
        pairs,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Small procedural house `seed`, its Imitate episode's RGB-D map (built with `config`).
    fn imitate_map(seed: u64, config: &TeachConfig) -> (Scene, NavigationMap, RgbdMap) {
        use mnav_sim::episode::{Task, setup_episode};
        let scene = mnav_sim::house::procedural_house(seed, mnav_sim::house::HouseSize::Small);
        let geodesics = mnav_sim::route::route_planner(&scene, &config.robot);
        let setup = setup_episode(&scene, &geodesics, config, Task::Imitate, 0).unwrap();
        let (nav, map) = RgbdMap::build_episode(&scene, &setup, config, RgbdMatcher::default()).unwrap();
        (scene, nav, map)
    }

    fn render(scene: &Scene, config: &TeachConfig, pose: &Pose2) -> Frame {
        let mut frame = Frame::default();
        mnav_sim::render::Renderer::new().render(scene, &config.camera, pose, &mut frame);
        frame
    }

    /// The RGB-D localiser on a camera frame at a map keyframe's pose localises there, from the
    /// image and depth alone; without the depth (or the intrinsics) it says what it needs.
    #[test]
    fn the_localiser_localises_a_camera_frame_at_a_map_pose_and_needs_depth() {
        let config = TeachConfig {
            camera: CameraSpec {
                width: 160,
                height: 120,
                ..CameraSpec::default()
            },
            ..TeachConfig::default()
        };
        let (scene, nav, frames) = imitate_map(1, &config);
        let at = nav.recording.frames.len() / 2;
        let frame = render(&scene, &config, &nav.recording.poses[at]);
        let mut localiser = RgbdLocaliser::new(nav.map, nav.costs, nav.recording.run.pointmaps, frames);
        let size = mnav_core::ImageSize::new(frame.width, frame.height);
        let depth = mnav_core::DepthImage::from_metres(size, frame.depth.clone()).unwrap();
        let k = sim_intrinsics(&config.camera).unwrap();
        fn camera<'a>(
            frame: &'a Frame,
            k: [f64; 4],
            depth: Option<&'a mnav_core::DepthImage>,
        ) -> crate::localiser::CameraImage<'a> {
            crate::localiser::CameraImage {
                rgb: &frame.rgb,
                width: frame.width,
                height: frame.height,
                hfov: None,
                intrinsics: Some(k),
                depth,
            }
        }
        let k = [k.fx, k.fy, k.cx, k.cy].map(f64::from);
        let image = |depth| camera(&frame, k, depth);
        let mut timings = StageSeconds::new();
        let missing = localiser.localise(
            &Sight {
                image: Some(image(None)),
                ground_truth: None,
            },
            &mnav_core::CpuMinPlus,
            &mut timings,
        );
        assert!(matches!(missing, Err(NavError::Sight(why)) if why.contains("depth")));
        // Lost at first, it searches the whole map: the first view localises, at the frame where
        // the camera stands.
        let sight = Sight {
            image: Some(image(Some(&depth))),
            ground_truth: None,
        };
        let localised = localiser
            .localise(&sight, &mnav_core::CpuMinPlus, &mut timings)
            .expect("localised from the first view");
        let last = localiser.tracker().last().expect("no longer lost") as usize;
        assert!(
            last.abs_diff(at) <= 2,
            "tracked frame {last}, camera at map frame {at}"
        );
        assert!(localised.costmap.cost_to_go(&localised.pointmap).is_some());
        assert!(timings.contains_key("features") && timings.contains_key("localise_and_costmap"));
    }

    /// The map frames' relative poses from the teach run agree with the keyframes' true poses
    /// over the temporal window, and the whole route is one piece.
    #[test]
    fn the_map_frames_are_placed_where_they_were_rendered() {
        let (_, nav, map) = imitate_map(2, &TeachConfig::default());
        let poses = &nav.recording.poses;
        assert_eq!(map.poses().len(), poses.len());
        let mut checked = 0;
        for a in 0..poses.len() {
            for b in a + 1..(a + 5).min(poses.len()) {
                let estimate = map.poses().relative(b as u32, a as u32).expect("one piece");
                let truth = relative_camera_pose(&poses[b], &poses[a]);
                for p in [[0.0f32, 0.0, 1.0], [1.0, 0.5, 3.0], [-1.0, -0.5, 2.0]] {
                    let p = nalgebra::Point3::from(p);
                    let error = (estimate * p - truth * p).norm();
                    assert!(error < 0.05 * (b - a) as f32, "{a} → {b}: {error} m off at {p:?}");
                }
                checked += 1;
            }
        }
        assert!(checked > 50, "{checked}");
    }

    /// A state costed as if tracked there (training data) localises at its keyframe with costs.
    #[test]
    fn a_state_is_costed_through_the_keyframe_its_view_overlaps_most() {
        let config = TeachConfig::default();
        let (scene, nav, map) = imitate_map(1, &config);
        let at = nav.recording.poses.len() / 3;
        let pose = nav.recording.poses[at];
        let frame = render(&scene, &config, &pose);
        let view = map
            .costmap_at(&nav, &frame, &pose, &mnav_core::CpuMinPlus)
            .unwrap();
        assert!(view.candidates.contains(&(at as u32)), "{:?}", view.candidates);
        assert!(view.costmap.cost_to_go(&view.pointmap).is_some());
    }

    /// A turn in place past a smooth cabinet (house 10012's teach route, keyframes 101–103): the
    /// features refuse the pairs across the middle view, so without odometry the teach run's graph
    /// splits there; with it each pair is matched, and its matches agree with the true geometry.
    #[test]
    fn window_pairs_the_features_refuse_are_matched_from_odometry() {
        let config = TeachConfig::default();
        let scene = mnav_sim::house::procedural_house(10012, mnav_sim::house::HouseSize::Medium);
        let poses: Vec<Pose2> = [-1.1618671f32, -1.4618669, -1.7618666]
            .map(|yaw| Pose2 {
                x: 12.078202,
                z: 5.336762,
                yaw,
            })
            .to_vec();
        let matcher = RgbdMatcher::default();
        let frames: Vec<Frame> = poses.iter().map(|p| render(&scene, &config, p)).collect();
        let prepared: Vec<PreparedImage> = frames
            .iter()
            .map(|f| matcher.prepare(rgbd_image(f, &config.camera).unwrap()).unwrap())
            .collect();
        let run = |odometry| {
            match_frames(&matcher, &prepared, 2, &[], 0, odometry, &mut |_, _| true)
                .unwrap()
                .unwrap()
        };
        let without = run(None);
        assert!(
            without.pairs.iter().all(|p| p.matches.is_empty()),
            "the features alone match {:?}",
            without.pairs.iter().map(|p| p.matches.len()).collect::<Vec<_>>()
        );
        let with = run(Some(&poses));
        assert_eq!(with.pairs.len(), 3);
        let k = sim_intrinsics(&config.camera).unwrap();
        for pair in &with.pairs {
            let (a, b) = (pair.frame_a as usize, pair.frame_b as usize);
            assert!(
                pair.matches.len() >= 1_000,
                "{a}-{b}: {} matches",
                pair.matches.len()
            );
            let truth = relative_camera_pose(&poses[b], &poses[a]);
            let close = pair
                .matches
                .iter()
                .filter(|&&(pa, pb)| {
                    let p = truth * prepared[a].image.point_at(pa).unwrap();
                    k.project(&p)
                        .is_some_and(|[u, v]| (u - pb.x as f32).hypot(v - pb.y as f32) < 2.0)
                })
                .count();
            assert!(
                close as f32 >= 0.95 * pair.matches.len() as f32,
                "{a}-{b}: {close} of {} within 2 px",
                pair.matches.len()
            );
        }
    }
}
