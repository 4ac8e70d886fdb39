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
