//! The simulator as a ROS 2 robot: a [`RealTimeRobot`] behind the same topics a real one has.
//!
//! Each simulation step (the robot's camera rate, 10 Hz by default) publishes, in this order,
//! `ground_truth/odom` (the true pose, as Gazebo's ground-truth plugins publish it),
//! `camera/depth/camera_info` and `camera/depth/image_raw` (16UC1 millimetres, registered to the
//! colour camera), `camera/camera_info`, `camera/image_raw/compressed` (JPEG), `camera/image_raw`
//! (rgb8) and `odom`,
//! all stamped with the step's time on the wall clock, so a subscriber pairs each camera frame with
//! its ground truth by stamp. The newest `cmd_vel` (`Twist` or
//! `TwistStamped`) drives the robot; the simulator's watchdog treats a command older than its
//! timeout (250 ms) as zero, so the robot stops by itself when its driver goes away.
//!
//! Odometry starts at the origin where the robot starts, as wheel odometry does: x forward, y left,
//! yaw counter-clockwise (REP 103). The ground truth is in the world frame (`world`: the scene's
//! floor frame in ROS axes, [`ground_truth_pose`] turns it back into the simulator's pose).
//!
//! The node takes any zenoh session: its own process's (`mast3r-nav sim-robot`), or the server's,
//! to run in-process. It runs on a thread of its own (rendering is CPU work), until
//! [`SimRobotNode::shutdown`] or drop.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use mnav_sim::realtime::{RealTimeRobot, Tick};
use mnav_sim::render::Pose2;
use nalgebra::{Isometry2, Vector2};
use tracing::{debug, warn};

use crate::RobotError;
use crate::depth::depth_to_image;
use crate::keys::{KeyStyle, MessageType, RobotTopics};
use crate::msgs::{
    CameraInfo, CompressedImage, Header, Image, Odometry, Point, Pose, PoseWithCovariance, Quaternion, Time,
    Twist, TwistStamped, TwistWithCovariance, decode_velocity_command,
};
use crate::node::{Delivery, Received, RosNode, Shared, TopicPublisher, lock};
use crate::rmw::Qos;

/// What the simulated robot publishes and how it names itself.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SimRobotOptions {
    /// ROS namespace of the robot's topics (`""` for none).
    pub namespace: String,
    pub style: KeyStyle,
    /// The ROS node name it appears as.
    pub node_name: String,
    /// JPEG quality of `camera/image_raw/compressed`, 1-100.
    pub jpeg_quality: u8,
    pub publish_compressed: bool,
    pub publish_raw: bool,
    /// `camera/depth/image_raw` (16UC1 millimetres, registered to the colour camera, as Gazebo's
    /// RGB-D camera publishes it) and `camera/depth/camera_info`.
    pub publish_depth: bool,
    /// Whom its topics reach: [`Reach::Process`] keeps the robot private to the session's process
    /// (no other peer sees it or drives it).
    pub reach: crate::node::Reach,
}

impl Default for SimRobotOptions {
    fn default() -> Self {
        Self {
            namespace: String::new(),
            style: KeyStyle::Bridge,
            node_name: "mast3r_nav_sim_robot".to_string(),
            jpeg_quality: 80,
            publish_compressed: true,
            publish_raw: true,
            publish_depth: true,
            reach: crate::node::Reach::Network,
        }
    }
}

/// Counters of a running node.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SimRobotStats {
    /// Steps published.
    pub frames: u64,
    /// Steps simulated but not published because the node fell behind the camera rate.
    pub skipped_frames: u64,
    pub commands: u64,
    /// `cmd_vel` samples that were not a `Twist` or `TwistStamped`.
    pub rejected_commands: u64,
}

/// The newest velocity command and when it arrived (seconds on the node's clock).
#[derive(Debug, Clone, Copy)]
struct PendingCommand {
    twist: Twist,
    at: f64,
    applied: bool,
}

/// A simulated robot publishing on zenoh; stops when shut down or dropped.
#[derive(Debug)]
pub struct SimRobotNode {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<Result<(), RobotError>>>,
    stats: Shared<SimRobotStats>,
    topics: RobotTopics,
}

struct Publishers {
    camera_info: TopicPublisher,
    compressed: Option<TopicPublisher>,
    raw: Option<TopicPublisher>,
    /// Depth image and its camera info.
    depth: Option<(TopicPublisher, TopicPublisher)>,
    odom: TopicPublisher,
    ground_truth: TopicPublisher,
}

impl SimRobotNode {
    /// Declares the robot's publishers and `cmd_vel` subscription on `session` and starts stepping
    /// `robot`. The robot's own rate and watchdog ([`mnav_sim::realtime::RealTimeConfig`]) apply;
    /// its clock is restarted at zero here.
    pub fn spawn(
        session: &zenoh::Session,
        robot: RealTimeRobot,
        options: SimRobotOptions,
    ) -> Result<Self, RobotError> {
        let topics = RobotTopics::new(&options.namespace)?;
        let node = RosNode::new(session, options.style, &options.namespace, &options.node_name)?
            .with_reach(options.reach);
        let publishers = Publishers {
            camera_info: node.publisher(
                &topics.camera_info,
                MessageType::of::<CameraInfo>(),
                Qos::DEFAULT,
                Delivery::Urgent,
            )?,
            compressed: options
                .publish_compressed
                .then(|| {
                    node.publisher(
                        &topics.image_compressed,
                        MessageType::of::<CompressedImage>(),
                        Qos::SENSOR_DATA,
                        Delivery::Latest,
                    )
                })
                .transpose()?,
            raw: options
                .publish_raw
                .then(|| {
                    node.publisher(
                        &topics.image_raw,
                        MessageType::of::<Image>(),
                        Qos::SENSOR_DATA,
                        Delivery::Latest,
                    )
                })
                .transpose()?,
            depth: options
                .publish_depth
                .then(|| -> Result<_, RobotError> {
                    Ok((
                        node.publisher(
                            &topics.depth_image,
                            MessageType::of::<Image>(),
                            Qos::SENSOR_DATA,
                            Delivery::Latest,
                        )?,
                        node.publisher(
                            &topics.depth_camera_info,
                            MessageType::of::<CameraInfo>(),
                            Qos::DEFAULT,
                            Delivery::Urgent,
                        )?,
                    ))
                })
                .transpose()?,
            odom: node.publisher(
                &topics.odom,
                MessageType::of::<Odometry>(),
                Qos::DEFAULT,
                Delivery::Urgent,
            )?,
            ground_truth: node.publisher(
                &topics.ground_truth,
                MessageType::of::<Odometry>(),
                Qos::DEFAULT,
                Delivery::Urgent,
            )?,
        };
        let clock = Instant::now();
        let stats: Shared<SimRobotStats> = Shared::default();
        let pending: Shared<Option<PendingCommand>> = Shared::default();
        let on_command = {
            let (p, s) = (pending.clone(), stats.clone());
            Arc::new(move |r: Received<'_>| match decode_velocity_command(&r.payload) {
                Ok(twist) => {
                    let at = r.received_at.saturating_duration_since(clock).as_secs_f64();
                    *lock(&p) = Some(PendingCommand {
                        twist,
                        at,
                        applied: false,
                    });
                    lock(&s).commands += 1;
                }
                Err(error) => {
                    let mut stats = lock(&s);
                    stats.rejected_commands += 1;
                    if stats.rejected_commands % 100 == 1 {
                        warn!(key = r.key, "dropping a malformed velocity command: {error}");
                    }
                }
            })
        };
        // Bridge keys do not name the type, so one subscription hears both kinds of command; rmw
        // keys do, so a second subscription takes TwistStamped (Nav2's stamped cmd_vel).
        let mut command_types = vec![MessageType::of::<Twist>()];
        if options.style.is_rmw() {
            command_types.push(MessageType::of::<TwistStamped>());
        }
        let mut command_subscriptions = Vec::new();
        for ty in command_types {
            let on_command = on_command.clone();
            command_subscriptions
                .push(node.subscribe(&topics.cmd_vel, ty, Qos::DEFAULT, move |r| on_command(r))?);
        }
        let stop = Arc::new(AtomicBool::new(false));
        let worker = Worker {
            robot: rebase_clock(robot),
            publishers,
            pending,
            stats: stats.clone(),
            stop: stop.clone(),
            clock,
            wall_at_clock_ns: crate::wall_clock_ns(),
            jpeg_quality: options.jpeg_quality.clamp(1, 100),
        };
        let thread = std::thread::Builder::new()
            .name("sim-robot".into())
            .spawn(move || {
                // The subscription and node live (and keep their liveliness tokens) as long as the loop.
                let _keep = (command_subscriptions, node);
                worker.run()
            })
            .map_err(|e| RobotError::Thread(e.to_string()))?;
        Ok(Self {
            stop,
            thread: Some(thread),
            stats,
            topics,
        })
    }

    pub fn topics(&self) -> &RobotTopics {
        &self.topics
    }

    pub fn stats(&self) -> SimRobotStats {
        *lock(&self.stats)
    }

    /// Whether the node's loop is still running (it ends early only if publishing fails).
    pub fn is_running(&self) -> bool {
        self.thread.as_ref().is_some_and(|t| !t.is_finished())
    }

    /// Stops the loop, undeclares everything and returns the final counters, or the error that
    /// ended the loop early.
    pub fn shutdown(mut self) -> Result<SimRobotStats, RobotError> {
        self.stop_and_join()?;
        Ok(self.stats())
    }

    fn stop_and_join(&mut self) -> Result<(), RobotError> {
        self.stop.store(true, Ordering::Relaxed);
        match self.thread.take() {
            Some(thread) => thread
                .join()
                .map_err(|_| RobotError::Thread("the simulated robot's thread panicked".into()))?,
            None => Ok(()),
        }
    }
}

impl Drop for SimRobotNode {
    fn drop(&mut self) {
        if let Err(error) = self.stop_and_join() {
            warn!("simulated robot: {error}");
        }
    }
}

/// The same robot on the node's clock, which starts at zero.
fn rebase_clock(mut robot: RealTimeRobot) -> RealTimeRobot {
    robot.restart_clock(0.0);
    robot
}

struct Worker {
    robot: RealTimeRobot,
    publishers: Publishers,
    pending: Shared<Option<PendingCommand>>,
    stats: Shared<SimRobotStats>,
    stop: Arc<AtomicBool>,
    clock: Instant,
    wall_at_clock_ns: i64,
    jpeg_quality: u8,
}

/// The longest the loop sleeps before looking at the stop flag again.
const STOP_POLL: Duration = Duration::from_millis(20);

impl Worker {
    fn run(mut self) -> Result<(), RobotError> {
        let start = self.robot.pose();
        while !self.stop.load(Ordering::Relaxed) {
            let now = self.clock.elapsed().as_secs_f64();
            self.apply_newest_command();
            if let Some(tick) = self.robot.advance(now) {
                self.publish(&tick, &start)?;
                let mut stats = lock(&self.stats);
                stats.frames += 1;
                stats.skipped_frames += u64::from(tick.steps.saturating_sub(1));
            }
            let wait = self.robot.next_frame_at() - self.clock.elapsed().as_secs_f64();
            if wait > 0.0 {
                std::thread::sleep(Duration::from_secs_f64(wait).min(STOP_POLL));
            }
        }
        debug!("simulated robot stopped");
        Ok(())
    }

    fn apply_newest_command(&mut self) {
        let command = {
            let mut pending = lock(&self.pending);
            match pending.as_mut() {
                Some(c) if !c.applied => {
                    c.applied = true;
                    Some(*c)
                }
                _ => None,
            }
        };
        if let Some(c) = command {
            // The watchdog measures the command's age from its arrival, on the node's clock.
            self.robot
                .command(c.twist.linear.x as f32, c.twist.angular.z as f32, c.at);
        }
    }

    fn header(&self, tick: &Tick, frame_id: &str) -> Header {
        Header {
            stamp: Time::from_nanoseconds(self.wall_at_clock_ns + (tick.stamp * 1e9).round() as i64),
            frame_id: frame_id.to_string(),
        }
    }

    fn publish(&self, tick: &Tick, start: &Pose2) -> Result<(), RobotError> {
        let camera = *self.robot.camera();
        let frame = self.robot.frame();
        let camera_header = self.header(tick, "camera_optical_frame");
        // First, so that a subscriber holds the pose when the frame with the same stamp arrives.
        self.publishers.ground_truth.put(&odometry(
            Header {
                frame_id: "world".to_string(),
                ..camera_header.clone()
            },
            &Pose2::default(),
            tick,
        ))?;
        // The simulator's pixel (u, v) is centred at u + 0.5 from its principal point; ROS puts
        // pixel centres at integers, so its principal point is half a pixel less.
        let [cx, cy] = camera.principal_point();
        let info = CameraInfo::pinhole(
            camera_header.clone(),
            frame.width,
            frame.height,
            f64::from(camera.focal()),
            f64::from(cx) - 0.5,
            f64::from(cy) - 0.5,
        );
        // Depth before colour, so that a subscriber holds it when the colour frame arrives.
        if let Some((image, depth_info)) = &self.publishers.depth {
            let size = mnav_core::ImageSize::new(frame.width, frame.height);
            let depth = mnav_core::DepthImage::from_metres(size, frame.depth.clone()).map_err(|e| {
                RobotError::Image {
                    topic: image.topic().to_string(),
                    reason: e.to_string(),
                }
            })?;
            depth_info.put(&info)?;
            image.put(&depth_to_image(camera_header.clone(), &depth))?;
        }
        self.publishers.camera_info.put(&info)?;
        if let Some(publisher) = &self.publishers.compressed {
            let mut jpeg = Vec::with_capacity(frame.rgb.len() / 8);
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, self.jpeg_quality)
                .encode(
                    &frame.rgb,
                    frame.width,
                    frame.height,
                    image::ExtendedColorType::Rgb8,
                )
                .map_err(|e| RobotError::Image {
                    topic: publisher.topic().to_string(),
                    reason: format!("JPEG encoding failed: {e}"),
                })?;
            publisher.put(&CompressedImage {
                header: camera_header.clone(),
                format: "rgb8; jpeg compressed bgr8".to_string(),
                data: jpeg,
            })?;
        }
        if let Some(publisher) = &self.publishers.raw {
            publisher.put(&Image {
                header: camera_header,
                height: frame.height,
                width: frame.width,
                encoding: "rgb8".to_string(),
                is_bigendian: 0,
                step: frame.width * 3,
                data: frame.rgb.clone(),
            })?;
        }
        self.publishers
            .odom
            .put(&odometry(self.header(tick, "odom"), start, tick))
    }
}

/// Odometry of `tick` relative to `start`, in ROS axes (see [`ros_pose`]).
fn odometry(header: Header, start: &Pose2, tick: &Tick) -> Odometry {
    let relative = ros_pose(start).inv_mul(&ros_pose(&tick.pose));
    let (forward, left) = (relative.translation.x, relative.translation.y);
    let yaw = relative.rotation.angle();
    Odometry {
        header,
        child_frame_id: "base_link".to_string(),
        pose: PoseWithCovariance {
            pose: Pose {
                position: Point {
                    x: forward,
                    y: left,
                    z: 0.0,
                },
                orientation: Quaternion::from_yaw(yaw),
            },
            covariance: [0.0; 36],
        },
        twist: TwistWithCovariance {
            twist: Twist::planar(f64::from(tick.linear_velocity), f64::from(tick.angular_velocity)),
            covariance: [0.0; 36],
        },
    }
}

/// A simulator floor pose in ROS axes (z up): the simulator's floor frame turns clockwise with
/// growing yaw (y up, see `mnav_sim::robot`), ROS's counter-clockwise, so its z is ROS's −y and
/// the yaw flips.
pub fn ros_pose(pose: &Pose2) -> Isometry2<f64> {
    Isometry2::new(
        Vector2::new(f64::from(pose.x), -f64::from(pose.z)),
        -f64::from(pose.yaw),
    )
}

/// The inverse of [`ros_pose`].
pub fn sim_pose(pose: &Isometry2<f64>) -> Pose2 {
    Pose2 {
        x: pose.translation.x as f32,
        z: (-pose.translation.y) as f32,
        yaw: mnav_sim::robot::wrap_angle(-pose.rotation.angle() as f32),
    }
}

/// The simulator's world pose of a ground-truth pose (ROS axes, the world frame of
/// `ground_truth/odom`): exact for the poses the node publishes.
pub fn ground_truth_pose(ground_truth: &Isometry2<f64>) -> Pose2 {
    sim_pose(ground_truth)
}

/// The simulator's world pose of an odometry pose (ROS axes) that started at `start`: the inverse
/// of what the node publishes.
pub fn world_pose(start: &Pose2, odometry: &Isometry2<f64>) -> Pose2 {
    sim_pose(&(ros_pose(start) * odometry))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tick(x: f32, z: f32, yaw: f32) -> Tick {
        Tick {
            sequence: 1,
            stamp: 0.1,
            pose: Pose2 { x, z, yaw },
            linear_velocity: 0.25,
            angular_velocity: 0.5,
            collided: false,
            steps: 1,
        }
    }

    #[test]
    fn world_pose_inverts_odometry() {
        let start = Pose2 {
            x: 2.0,
            z: -1.0,
            yaw: 0.7,
        };
        for (x, z, yaw) in [(3.0, 0.5, 1.2), (2.0, -1.0, 0.7), (-4.0, 2.0, -2.5)] {
            let o = odometry(Header::default(), &start, &tick(x, z, yaw));
            let p = o.pose.pose.position;
            let back = world_pose(
                &start,
                &Isometry2::new(Vector2::new(p.x, p.y), o.pose.pose.orientation.yaw()),
            );
            assert!((back.x - x).abs() < 1e-5 && (back.z - z).abs() < 1e-5, "{back:?}");
            assert!(
                mnav_sim::robot::wrap_angle(back.yaw - yaw).abs() < 1e-5,
                "{back:?}"
            );
        }
    }

    #[test]
    fn ground_truth_gives_the_world_pose_back_exactly() {
        for (x, z, yaw) in [
            (1.25, -3.5, 0.3),
            (-7.0, 2.0, -2.9),
            (0.0, 0.0, 0.0),
            (4.1, 0.7, 3.1),
        ] {
            let o = odometry(Header::default(), &Pose2::default(), &tick(x, z, yaw));
            let p = o.pose.pose.position;
            let back = ground_truth_pose(&Isometry2::new(
                Vector2::new(p.x, p.y),
                o.pose.pose.orientation.yaw(),
            ));
            assert_eq!((back.x, back.z), (x, z));
            assert!((back.yaw - yaw).abs() < 1e-6, "{} vs {yaw}", back.yaw);
        }
    }

    #[test]
    fn odometry_is_relative_to_the_start_in_ros_axes() {
        let start = Pose2 {
            x: 1.0,
            z: 2.0,
            yaw: std::f32::consts::FRAC_PI_2,
        };
        // Forward from a start facing +z (yaw π/2) is +z in the floor frame.
        let o = odometry(Header::default(), &start, &tick(1.0, 3.0, start.yaw));
        let p = o.pose.pose.position;
        assert!((p.x - 1.0).abs() < 1e-6 && p.y.abs() < 1e-6, "{p:?}");
        // A left turn lowers the simulator's yaw and raises ROS's.
        let o = odometry(Header::default(), &start, &tick(1.0, 2.0, start.yaw - 0.3));
        assert!((o.pose.pose.orientation.yaw() - 0.3).abs() < 1e-6);
        // The robot's right (sim (-sin, cos) = (-1, 0) here) is ROS -y.
        let o = odometry(Header::default(), &start, &tick(0.0, 2.0, start.yaw));
        assert!(
            (o.pose.pose.position.y + 1.0).abs() < 1e-6,
            "{:?}",
            o.pose.pose.position
        );
        assert_eq!(o.twist.twist, Twist::planar(0.25, 0.5));
        assert_eq!(o.child_frame_id, "base_link");
    }
}
