//! The robot the server drives: a link on the server's zenoh session and, by default, the built-in
//! simulator running in-process on the same session (a robot like any other: it only speaks the ROS
//! 2 topics). The simulator's ground truth (scene, start pose) is kept here for the oracle matcher
//! and the floor-plan view; nothing else reads it.

use std::sync::{Arc, Mutex};

use anyhow::{Context, Result};
use mnav_protocol::api::{FloorPlanInfo, ImageSize, Odometry, RobotInfo, TopicInfo};

/// Floor-plan pixels per metre.
const FLOORPLAN_SCALE: f32 = 40.0;
use mnav_robot::link::{LinkOptions, RobotLink, ZenohRobotLink};
use mnav_robot::sim_node::{SimRobotNode, SimRobotOptions, world_pose};
use mnav_sim::SceneSource;
use mnav_sim::realtime::{RealTimeConfig, RealTimeRobot};
use mnav_sim::render::{CameraSpec, Pose2};
use mnav_sim::robot::RobotSpec;
use mnav_sim::scene::Scene;
use nalgebra::Isometry2;

/// The built-in simulator as the server runs it.
pub struct SimWorld {
    /// The scene's source text, stored with recordings so maps can be rebuilt after a restart.
    pub source: String,
    pub scene: Arc<Scene>,
    pub camera: CameraSpec,
    pub spec: RobotSpec,
    pub rate: RealTimeConfig,
    session: zenoh::Session,
    /// Private to this process unless exposed (`--expose-sim`).
    reach: mnav_robot::node::Reach,
    /// Where the camera frames are rendered (the GPU when there is one).
    compute: Arc<crate::compute::Compute>,
    running: Mutex<Running>,
    floorplan: std::sync::OnceLock<(FloorPlanInfo, Arc<Vec<u8>>)>,
}

struct Running {
    node: Option<SimRobotNode>,
    /// Where the current node started: its odometry's origin.
    start: Pose2,
    /// Where the simulator first put the robot (a reset without a pose returns here).
    home: Pose2,
}

impl std::fmt::Debug for SimWorld {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimWorld").field("source", &self.source).finish()
    }
}

impl SimWorld {
    /// Builds the scene and starts the simulated robot on `session`.
    pub fn spawn(
        session: &zenoh::Session,
        source: &str,
        camera: CameraSpec,
        rate: RealTimeConfig,
        compute: Arc<crate::compute::Compute>,
        reach: mnav_robot::node::Reach,
    ) -> Result<Self> {
        let scene = source
            .parse::<SceneSource>()
            .with_context(|| format!("scene {source:?}"))?
            .build()
            .with_context(|| format!("building scene {source:?}"))?;
        let spec = RobotSpec::default();
        let home = mnav_sim::route::default_start(&scene, &spec)
            .with_context(|| format!("scene {source:?} has no free start pose"))?;
        let world = Self {
            source: source.to_string(),
            scene: Arc::new(scene),
            camera,
            spec,
            rate,
            session: session.clone(),
            reach,
            compute,
            running: Mutex::new(Running {
                node: None,
                start: home,
                home,
            }),
            floorplan: std::sync::OnceLock::new(),
        };
        world.place(None)?;
        Ok(world)
    }

    fn running(&self) -> std::sync::MutexGuard<'_, Running> {
        self.running.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Restarts the simulated robot at `pose` (its home pose if `None`); odometry restarts at zero.
    pub fn place(&self, pose: Option<Pose2>) -> Result<()> {
        let mut running = self.running();
        let pose = pose.unwrap_or(running.home);
        if !self.spec.fits(&self.scene, [pose.x, pose.z]) {
            anyhow::bail!(
                "the robot does not fit at ({:.2}, {:.2}): something is in the way",
                pose.x,
                pose.z
            );
        }
        if let Some(node) = running.node.take() {
            node.shutdown().context("stopping the simulated robot")?;
        }
        let mut robot = RealTimeRobot::new(
            (*self.scene).clone(),
            self.spec,
            self.camera,
            self.rate,
            pose,
            0.0,
        );
        if let Some(renderer) = self.compute.frame_renderer(&self.scene) {
            robot = robot.with_renderer(renderer);
        }
        running.node = Some(
            SimRobotNode::spawn(
                &self.session,
                robot,
                SimRobotOptions {
                    reach: self.reach,
                    ..SimRobotOptions::default()
                },
            )
            .context("starting the simulated robot")?,
        );
        running.start = pose;
        Ok(())
    }

    /// The ground-truth world pose of an odometry pose reported by the current node.
    pub fn world_pose(&self, odometry: &Isometry2<f64>) -> Pose2 {
        world_pose(&self.running().start, odometry)
    }

    /// The scene's floor plan (walls dark, furniture grey) as a PNG, and how it maps to the floor.
    pub fn floorplan(&self) -> (FloorPlanInfo, Arc<Vec<u8>>) {
        let (info, png) = self.floorplan.get_or_init(|| {
            let plan = mnav_sim::topdown::FloorPlan::new(&self.scene, FLOORPLAN_SCALE);
            let image = &plan.image;
            let mut png = Vec::new();
            let encoded = image::ImageEncoder::write_image(
                image::codecs::png::PngEncoder::new(&mut png),
                &image.rgb,
                image.width,
                image.height,
                image::ExtendedColorType::Rgb8,
            );
            if let Err(e) = encoded {
                tracing::warn!("floor plan PNG: {e}");
            }
            let info = FloorPlanInfo {
                width: image.width,
                height: image.height,
                origin: plan.origin(),
                pixels_per_metre: plan.pixels_per_metre(),
            };
            (info, Arc::new(png))
        });
        (*info, png.clone())
    }

    pub fn start(&self) -> Pose2 {
        self.running().start
    }

    pub fn shutdown(&self) {
        if let Some(node) = self.running().node.take()
            && let Err(e) = node.shutdown()
        {
            tracing::warn!("simulated robot: {e}");
        }
    }
}

/// The robot connection: the link and, when simulated, the simulator.
pub struct RobotHub {
    pub id: String,
    pub link: Arc<ZenohRobotLink>,
    pub sim: Option<SimWorld>,
}

impl std::fmt::Debug for RobotHub {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RobotHub")
            .field("id", &self.id)
            .field("sim", &self.sim)
            .finish()
    }
}

/// A topic counts as live when its newest message is at most this old.
const FRESH: std::time::Duration = std::time::Duration::from_secs(1);

impl RobotHub {
    pub fn open(session: &zenoh::Session, options: LinkOptions, sim: Option<SimWorld>) -> Result<Self> {
        let link = ZenohRobotLink::open(session, options).context("opening the robot link")?;
        Ok(Self {
            id: if sim.is_some() {
                "sim".into()
            } else {
                "robot".into()
            },
            link: Arc::new(link),
            sim,
        })
    }

    /// Why the robot's data cannot be trusted now: a topic with more than one publisher.
    pub fn conflict(&self) -> Option<String> {
        conflict_of(&self.link.connection())
    }

    pub fn info(&self) -> RobotInfo {
        let connection = self.link.connection();
        let mut warnings: Vec<String> = conflict_of(&connection).into_iter().collect();
        warnings.extend(
            connection
                .topics
                .iter()
                .filter_map(|t| t.last_rejection.as_ref().map(|why| format!("{}: {why}", t.topic))),
        );
        let frame = self.link.latest_frame().ok().flatten();
        RobotInfo {
            id: self.id.clone(),
            kind: if self.sim.is_some() { "simulated" } else { "zenoh" }.into(),
            connected: !connection.topics.is_empty() && connection.all_fresh(FRESH),
            topics: connection
                .topics
                .iter()
                .map(|t| TopicInfo {
                    topic: t.topic.clone(),
                    messages: t.messages,
                    rejected: t.rejected,
                    age_seconds: t.last_message_age.map(|a| a.as_secs_f64()),
                    publishers: t.publishers as u32,
                    required: t.required,
                })
                .collect(),
            intrinsics: frame
                .as_ref()
                .and_then(|f| f.intrinsics)
                .map(|k| [k.fx, k.fy, k.cx, k.cy]),
            camera: frame.map(|f| ImageSize {
                width: f.width,
                height: f.height,
            }),
            camera_height: self.sim.as_ref().map(|s| f64::from(s.camera.mount_height)),
            odometry: self.link.odometry().map(|o| Odometry {
                pose: {
                    let p = o.pose();
                    [p.translation.x, p.translation.y, p.rotation.angle()]
                },
                velocity: [o.linear(), o.angular()],
            }),
            scene: self.sim.as_ref().map(|s| s.source.clone()),
            warnings,
        }
    }
}

/// The topics that more than one publisher sends on, as a warning.
fn conflict_of(connection: &mnav_robot::link::ConnectionState) -> Option<String> {
    let crowded: Vec<String> = connection
        .topics
        .iter()
        .filter(|t| t.publishers > 1)
        .map(|t| format!("{} ({} publishers)", t.topic, t.publishers))
        .collect();
    (!crowded.is_empty()).then(|| {
        format!(
            "more than one robot publishes on {}: their frames and odometry would mix",
            crowded.join(", ")
        )
    })
}
