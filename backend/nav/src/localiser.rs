//! How the agent knows where the robot is on the map: a [`Localiser`] turns what the robot sees
//! ([`Sight`]) into the WayPixel costmap of its view through the map frame it matched best. The
//! simulator's oracle ([`OracleLocaliser`]) and MASt3R ([`crate::mast3r::Mast3rLocaliser`]) are
//! the two today; every localiser takes the same input.

use std::sync::Arc;
use std::time::Instant;

use mnav_core::{Goal, MinPlusBackend, Pointmap, WayPixelCostmap};
use mnav_protocol::StageSeconds;
use mnav_sim::navigation::NavigationMap;
use mnav_sim::render::{Frame, Pose2, Renderer, camera_to_world};
use mnav_sim::scene::Scene;

use crate::NavError;

/// A camera image as the robot sent it.
#[derive(Debug, Clone, Copy)]
pub struct CameraImage<'a> {
    /// RGB, 3 bytes per pixel, row-major.
    pub rgb: &'a [u8],
    pub width: u32,
    pub height: u32,
    /// Horizontal field of view (radians), from the camera's intrinsics when it sent them.
    pub hfov: Option<f64>,
    /// Pinhole intrinsics `[fx, fy, cx, cy]` (pixels, centres at integers as in ROS's
    /// camera_info), when the camera sent them.
    pub intrinsics: Option<[f64; 4]>,
    /// Metric depth registered to the image, from an RGB-D camera.
    pub depth: Option<&'a mnav_core::DepthImage>,
}

/// What the robot sees this frame.
#[derive(Debug, Clone, Copy, Default)]
pub struct Sight<'a> {
    /// The camera frame (image localisers).
    pub image: Option<CameraImage<'a>>,
    /// The simulator's ground-truth pose of the camera frame (the oracle; as a simulator's
    /// ground-truth topic gives it).
    pub ground_truth: Option<Pose2>,
}

/// Where the robot is, as costs: the costmap of its view.
#[derive(Debug, Clone)]
pub struct Localised {
    pub costmap: WayPixelCostmap,
    /// The view's pointmap (in its camera frame), for the cost to go.
    pub pointmap: Pointmap,
    /// The map frame the costs came through (Eq. 4).
    pub reference: u32,
    /// The camera's horizontal field of view (radians).
    pub hfov: f32,
}

/// Something that localises camera frames on one map (planned to one goal).
pub trait Localiser: Send {
    /// The costmap of what the robot sees; the stages it ran go into `timings` (seconds).
    fn localise(
        &mut self,
        sight: &Sight,
        compute: &dyn MinPlusBackend,
        timings: &mut StageSeconds,
    ) -> Result<Localised, NavError>;

    /// Map nodes with a finite cost to the goal (none: no route there).
    fn reachable_nodes(&self) -> usize;

    /// Whose costmaps this localiser makes (picks a learnt controller's shipped weights).
    fn costmap_source(&self) -> crate::weights::CostmapSource {
        crate::weights::CostmapSource::Oracle
    }
}

/// The simulator's oracle (the published evaluation's): the view rendered at the ground-truth
/// pose, matched with the map frames nearest it.
pub struct OracleLocaliser {
    nav: Box<NavigationMap>,
    scene: Arc<Scene>,
    renderer: Renderer,
    frame: Frame,
    /// Views costed so far (seeds the matcher noise of each).
    index: u64,
}

impl OracleLocaliser {
    pub fn new(nav: NavigationMap, scene: Arc<Scene>) -> Self {
        Self {
            nav: Box::new(nav),
            scene,
            renderer: Renderer::new(),
            frame: Frame::default(),
            index: 0,
        }
    }

    /// The goal region's centroid on the floor plan (world `[x, z]`).
    pub fn goal_world(&self) -> Option<[f32; 2]> {
        goal_centroid(&self.nav, &self.nav.goal)
    }
}

/// The centroid on the floor plan of `goal`'s pixels in a simulated map.
pub fn goal_centroid(nav: &NavigationMap, goal: &Goal) -> Option<[f32; 2]> {
    let pointmap = nav.recording.run.pointmaps.get(goal.frame as usize)?;
    let pose = nav.recording.poses.get(goal.frame as usize)?;
    let height = nav.config().camera.mount_height;
    let (mut sx, mut sz, mut n) = (0f32, 0f32, 0f32);
    for p in &goal.pixels {
        if let Some(point) = pointmap.get(*p) {
            let w = camera_to_world(pose, height, &point);
            sx += w[0];
            sz += w[2];
            n += 1.0;
        }
    }
    (n > 0.0).then(|| [sx / n, sz / n])
}

impl Localiser for OracleLocaliser {
    fn localise(
        &mut self,
        sight: &Sight,
        compute: &dyn MinPlusBackend,
        timings: &mut StageSeconds,
    ) -> Result<Localised, NavError> {
        let pose = sight.ground_truth.ok_or(NavError::Sight(
            "the oracle localises with the simulator's ground-truth pose",
        ))?;
        let t = Instant::now();
        let camera = self.nav.config().camera;
        self.renderer.render(&self.scene, &camera, &pose, &mut self.frame);
        timings.insert("view".into(), t.elapsed().as_secs_f64());
        let t = Instant::now();
        self.index += 1;
        let view = self.nav.costmap_with(&self.frame, &pose, self.index, compute);
        timings.insert("localise_and_costmap".into(), t.elapsed().as_secs_f64());
        let view = view?;
        Ok(Localised {
            costmap: view.costmap,
            // The cost to go reads the view's exact geometry (the oracle knows it).
            pointmap: self.frame.pointmap(&camera),
            reference: view.reference_frame,
            hfov: camera.hfov_degrees.to_radians(),
        })
    }

    fn reachable_nodes(&self) -> usize {
        self.nav.costs.reachable_count()
    }
}

impl std::fmt::Debug for OracleLocaliser {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OracleLocaliser")
            .field("index", &self.index)
            .finish_non_exhaustive()
    }
}
