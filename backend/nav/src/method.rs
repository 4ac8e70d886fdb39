//! The navigation methods by name, and the one place where a name becomes something that drives:
//! a controller for a simulated episode ([`Method::controller`]) or the policy of the per-frame
//! pipeline ([`Method::costmap_policy`]).

use crate::weights::CostmapSource;
use std::path::Path;
use std::sync::Arc;

use mnav_control::{CostInput, PixelReactConfig};
use mnav_protocol::api::NavController;
use mnav_sim::episode::{Controller, EpisodeSetup, ExpertController};
use mnav_sim::geodesic::GeodesicMap;
use mnav_sim::navigation::NavigationMap;
use mnav_sim::robot::RobotSpec;
use mnav_sim::scene::Scene;

use crate::NavError;
use crate::controllers::{
    AnalyticController, DriveRecord, ImageRelativeController, LabelController, LearntController,
    ViewMatching, with_recovery,
};
use crate::pipeline::CostmapPolicy;
use crate::predictor::WaypointPredictor;

/// A way of driving to the goal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, clap::ValueEnum)]
pub enum Method {
    /// PixelReact: the learnt controller on the WayPixel costmap (the paper's method).
    #[value(name = "pixelreact")]
    PixelReact,
    /// ObjectReact-style: the learnt controller on the object-level WayObject costmap (needs the
    /// view's object instances: simulation only).
    #[value(name = "wayobject")]
    WayObject,
    /// Steers toward the image columns of lowest cost (no learning).
    #[value(name = "analytic")]
    Analytic,
    /// GNM-style: drives toward the next teach image (no costmap).
    #[value(name = "image-relative")]
    ImageRelative,
    /// The learnt controllers' ground-truth waypoints through their follower (privileged).
    #[value(name = "labels")]
    Labels,
    /// Follows the geodesic shortest path (privileged; the reference path).
    #[value(name = "expert")]
    Expert,
}

impl Method {
    /// Every method, in the evaluation table's order.
    pub const ALL: [Method; 6] = [
        Method::PixelReact,
        Method::WayObject,
        Method::Analytic,
        Method::ImageRelative,
        Method::Labels,
        Method::Expert,
    ];

    /// The name on the command line, in settings and in JSON.
    pub fn name(self) -> &'static str {
        match self {
            Method::PixelReact => "pixelreact",
            Method::WayObject => "wayobject",
            Method::Analytic => "analytic",
            Method::ImageRelative => "image-relative",
            Method::Labels => "labels",
            Method::Expert => "expert",
        }
    }

    /// The costmap the method's network reads, for the learnt methods.
    pub fn cost_input(self) -> Option<CostInput> {
        match self {
            Method::PixelReact => Some(CostInput::WayPixel),
            Method::WayObject => Some(CostInput::WayObject),
            _ => None,
        }
    }

    /// Whether the method localises on the episode's map (the others are privileged).
    pub fn needs_map(self) -> bool {
        !matches!(self, Method::Labels | Method::Expert)
    }

    /// The method's weights: the file at `path`, or the ones shipped in the binary for costmaps
    /// from `source`.
    pub fn weights(
        self,
        network: NetworkSize,
        path: Option<&Path>,
        source: CostmapSource,
    ) -> Result<Arc<[u8]>, NavError> {
        if self.cost_input().is_none() {
            return Err(NavError::NotLearnt { method: self });
        }
        match path {
            Some(p) => std::fs::read(p)
                .map(Arc::from)
                .map_err(|source| NavError::ReadWeights {
                    path: p.to_path_buf(),
                    source,
                }),
            None => self.shipped_weights(network, source).map(Arc::from),
        }
    }

    /// The weights shipped in the binary for `network` and costmaps from `source` (no copy).
    fn shipped_weights(self, network: NetworkSize, source: CostmapSource) -> Result<&'static [u8], NavError> {
        crate::weights::shipped(self, network, source).ok_or(NavError::NoShippedWeights {
            method: self,
            network,
        })
    }

    /// The controller that drives `episode` by this method. `Labels` and `Expert` need no map;
    /// the others localise on `episode.nav`.
    pub fn controller<'a>(
        self,
        episode: &Episode<'a>,
        options: &MethodOptions,
    ) -> Result<Box<dyn Controller + 'a>, NavError> {
        let nav = || {
            episode.nav.ok_or(NavError::Unsupported {
                method: self,
                reason: "needs the episode's map",
            })
        };
        let controller: Box<dyn Controller + 'a> = match self {
            Method::Expert => {
                let planner = episode.planner.ok_or(NavError::Unsupported {
                    method: self,
                    reason: "needs the route planner",
                })?;
                let expert =
                    ExpertController::new(planner, episode.geodesics, episode.setup.goal, episode.robot)
                        .ok_or(NavError::Unsupported {
                            method: self,
                            reason: "cannot reach the goal",
                        })?;
                // The reference path: never wrapped in the recovery.
                return Ok(Box::new(expert));
            }
            Method::Labels => Box::new(LabelController::new(episode.geodesics, episode.setup.goal)),
            Method::Analytic => Box::new(AnalyticController::new(episode.scene, nav()?, episode.matching)),
            Method::ImageRelative => {
                if let ViewMatching::Rgbd(_) = episode.matching {
                    return Err(NavError::Unsupported {
                        method: self,
                        reason: "localises with the oracle's matches only",
                    });
                }
                Box::new(ImageRelativeController::new(episode.scene, nav()?))
            }
            Method::PixelReact | Method::WayObject => {
                let weights = match &options.weights {
                    Some(w) => w,
                    None => self.shipped_weights(options.network, episode.matching.costmap_source())?,
                };
                let input = self.cost_input().unwrap_or(CostInput::WayPixel);
                let mut learnt = LearntController::new(
                    options.name.as_deref().unwrap_or(self.name()),
                    episode.scene,
                    nav()?,
                    episode.matching,
                    weights,
                    &options.network.config(),
                    input,
                )?
                .with_context_override(options.context);
                if let Some(record) = &options.record {
                    learnt = learnt.recording(record.clone());
                }
                Box::new(learnt)
            }
        };
        Ok(with_recovery(controller, !options.recovery))
    }

    /// The policy of the per-frame pipeline (costmap → command): `PixelReact` with the shipped
    /// weights or `Analytic`; the others need what only a simulated episode has.
    pub fn costmap_policy(self, source: CostmapSource) -> Result<CostmapPolicy, NavError> {
        match self {
            Method::PixelReact => {
                let network = NetworkSize::Small;
                let predictor = WaypointPredictor::load(
                    self.shipped_weights(network, source)?,
                    &network.config(),
                    CostInput::WayPixel,
                )?;
                tracing::debug!(
                    "pixelreact averages the current and {} earlier views",
                    predictor.context()
                );
                Ok(CostmapPolicy::learnt(predictor))
            }
            Method::Analytic => Ok(CostmapPolicy::analytic()),
            _ => Err(NavError::Unsupported {
                method: self,
                reason: "drives simulated episodes only (the navigation loop runs pixelreact or analytic)",
            }),
        }
    }
}

/// The navigation loop's controllers ([`Method::costmap_policy`] makes them).
impl From<NavController> for Method {
    fn from(controller: NavController) -> Self {
        match controller {
            NavController::PixelReact => Method::PixelReact,
            NavController::Analytic => Method::Analytic,
        }
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Method {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Method::ALL.into_iter().find(|m| m.name() == s).ok_or_else(|| {
            let names: Vec<&str> = Method::ALL.iter().map(|m| m.name()).collect();
            format!("unknown method {s:?} (expected one of {})", names.join(", "))
        })
    }
}

/// The size of a learnt controller's network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum NetworkSize {
    /// The shipped size (trained here).
    #[default]
    Small,
    /// The published ObjectReact sizes.
    Published,
}

impl NetworkSize {
    pub fn name(self) -> &'static str {
        match self {
            NetworkSize::Small => "small",
            NetworkSize::Published => "published",
        }
    }

    pub fn config(self) -> PixelReactConfig {
        match self {
            NetworkSize::Small => PixelReactConfig::small(),
            NetworkSize::Published => PixelReactConfig::published(),
        }
    }
}

impl std::fmt::Display for NetworkSize {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// What a method drives in: one simulated episode.
#[derive(Clone, Copy)]
pub struct Episode<'a> {
    pub scene: &'a Scene,
    pub setup: &'a EpisodeSetup,
    /// The scene's exact geodesics (labels, expert).
    pub geodesics: &'a GeodesicMap,
    /// The route planner's geodesics, with the route clearance (expert).
    pub planner: Option<&'a GeodesicMap>,
    /// The map built from the episode's teach run (every method but labels and expert).
    pub nav: Option<&'a NavigationMap>,
    /// How views are localised on `nav` (the oracle unless set).
    pub matching: ViewMatching<'a>,
    pub robot: RobotSpec,
}

impl<'a> Episode<'a> {
    /// An episode without its map (enough for labels and the expert with [`Self::with_planner`]).
    pub fn new(
        scene: &'a Scene,
        setup: &'a EpisodeSetup,
        geodesics: &'a GeodesicMap,
        robot: RobotSpec,
    ) -> Self {
        Self {
            scene,
            setup,
            geodesics,
            planner: None,
            nav: None,
            matching: ViewMatching::Oracle,
            robot,
        }
    }

    /// With the map built from the episode's teach run.
    pub fn with_map(self, nav: &'a NavigationMap) -> Self {
        Self {
            nav: Some(nav),
            ..self
        }
    }

    /// Localising views with the RGB-D matcher on `map` (built with `nav` by
    /// [`RgbdMap::build_episode`](crate::rgbd::RgbdMap::build_episode)) instead of the oracle.
    pub fn with_rgbd(self, map: &'a crate::rgbd::RgbdMap) -> Self {
        Self {
            matching: ViewMatching::Rgbd(map),
            ..self
        }
    }

    /// With an episode map, localised by the matcher that built it.
    pub fn with_episode_map(self, map: &'a crate::rgbd::EpisodeMap) -> Self {
        let with_nav = self.with_map(&map.nav);
        match &map.rgbd {
            Some(rgbd) => with_nav.with_rgbd(rgbd),
            None => with_nav,
        }
    }

    /// With the route planner's geodesics (the expert).
    pub fn with_planner(self, planner: &'a GeodesicMap) -> Self {
        Self {
            planner: Some(planner),
            ..self
        }
    }
}

/// How a method's controller is made.
#[derive(Clone, Default)]
pub struct MethodOptions {
    pub network: NetworkSize,
    /// Weights of a learnt method (default: the shipped ones).
    pub weights: Option<Arc<[u8]>>,
    /// Earlier views a learnt method averages (default: what its weights were trained for).
    pub context: Option<usize>,
    /// The stall recovery on top (every method but the expert; `eval`'s default).
    pub recovery: bool,
    /// The controller's name in summaries (default: the method's).
    pub name: Option<String>,
    /// Keep every costed view a learnt controller drove on.
    pub record: Option<DriveRecord>,
}

impl std::fmt::Debug for MethodOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MethodOptions")
            .field("network", &self.network)
            .field("weights", &self.weights.as_ref().map(|w| w.len()))
            .field("context", &self.context)
            .field("recovery", &self.recovery)
            .finish()
    }
}

impl std::fmt::Debug for Episode<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Episode")
            .field("robot", &self.robot)
            .finish_non_exhaustive()
    }
}
