//! The robot as the server sees it: the newest camera frame with its intrinsics, odometry, velocity
//! commands and how fresh each topic is.
//!
//! Frames are never queued: each new camera sample replaces the previous one, and a consumer that
//! is slower than the camera simply gets the newest frame when it asks. Decoding (JPEG or raw
//! pixels to RGB) happens when a frame is asked for, once per frame, not on zenoh's receive thread.
//!
//! The link guards the robot's state against what it receives: images larger than
//! [`LinkOptions::max_image_pixels`] are refused before they are decoded, odometry with non-finite
//! values is refused, and each topic counts the publishers it heard from in the last
//! [`PUBLISHER_WINDOW`] ([`TopicStatus::publishers`]): two robots on one topic would interleave
//! their frames and odometry, which the server refuses to record.

use std::collections::VecDeque;
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use mnav_core::{DepthImage, ImageSize};
use nalgebra::{Isometry2, Vector2};
use tokio::sync::watch;
use tracing::warn;

use crate::RobotError;
use crate::depth::depth_from_image;
use crate::keys::{KeyStyle, MessageType, RobotTopics, TopicName};
use crate::msgs::{
    CameraInfo, CompressedImage, Header, Image, Odometry, RosMessage, Time, Twist, TwistStamped,
};
use crate::node::{Delivery, Received, RosNode, TopicPublisher, TopicSubscription, lock};
use crate::rmw::Qos;

/// What the server needs from a robot.
pub trait RobotLink: Send + Sync {
    /// The newest camera frame, decoded to RGB; `None` before the first one arrives.
    fn latest_frame(&self) -> Result<Option<Arc<CameraFrame>>, RobotError>;
    /// The newest odometry message; `None` before the first one arrives.
    fn odometry(&self) -> Option<OdometryReading>;
    /// Sends a velocity command. Robots stop by themselves when commands stop coming (their
    /// watchdog), so a controller sends at a steady rate, not once.
    fn send_velocity(&self, command: VelocityCommand) -> Result<(), RobotError>;
    /// Message counts and the age of the newest message on each subscribed topic.
    fn connection(&self) -> ConnectionState;
}

/// A forward speed (m/s) and turn rate (rad/s, positive = left, REP 103).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct VelocityCommand {
    pub linear: f64,
    pub angular: f64,
}

impl VelocityCommand {
    pub const STOP: VelocityCommand = VelocityCommand {
        linear: 0.0,
        angular: 0.0,
    };
}

/// A pinhole camera's intrinsics in ROS's convention (pixel centres at integer coordinates).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraIntrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl CameraIntrinsics {
    /// The `k` matrix of a `CameraInfo`; `None` for an uncalibrated camera (`k[0] == 0`).
    pub fn from_camera_info(info: &CameraInfo) -> Option<Self> {
        (info.k[0] > 0.0 && info.k[4] > 0.0).then_some(Self {
            width: info.width,
            height: info.height,
            fx: info.k[0],
            fy: info.k[4],
            cx: info.k[2],
            cy: info.k[5],
        })
    }
}

/// The planar pose of an odometry message: position (m) on the floor and heading (rad,
/// counter-clockwise), ROS axes.
fn planar_pose(odometry: &Odometry) -> Isometry2<f64> {
    let p = &odometry.pose.pose;
    Isometry2::new(Vector2::new(p.position.x, p.position.y), p.orientation.yaw())
}

/// A decoded camera frame.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraFrame {
    /// Frames received by this link so far, this one included.
    pub sequence: u64,
    pub header: Header,
    pub width: u32,
    pub height: u32,
    /// RGB, 3 bytes per pixel, row-major.
    pub rgb: Vec<u8>,
    /// From the newest `camera_info` of the same image size, if any arrived.
    pub intrinsics: Option<CameraIntrinsics>,
    /// Metric depth registered to this frame (same stamp and size) from
    /// `camera/aligned_depth_to_color/image_raw` or `camera/depth/image_raw`; `None` from a
    /// colour-only camera.
    pub depth: Option<Arc<DepthImage>>,
    /// The planar pose (world frame, ROS axes) a simulator published on `ground_truth/odom` with
    /// this frame's stamp; `None` from a real robot.
    pub ground_truth: Option<Isometry2<f64>>,
    pub received_at: Instant,
}

impl CameraFrame {
    /// When the frame arrived, in Unix seconds on this machine's clock (the robot's own stamps
    /// may come from a clock that is not synchronised with ours).
    pub fn captured_at(&self) -> f64 {
        unix_seconds_of(self.received_at)
    }
}

/// An [`Instant`] of the past as Unix seconds.
pub fn unix_seconds_of(at: Instant) -> f64 {
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0);
    now - at.elapsed().as_secs_f64()
}

/// The newest odometry and when it arrived.
#[derive(Debug, Clone, PartialEq)]
pub struct OdometryReading {
    pub odometry: Odometry,
    pub received_at: Instant,
}

impl OdometryReading {
    /// Position (m) and heading (rad, counter-clockwise) in the odometry frame.
    pub fn pose(&self) -> Isometry2<f64> {
        planar_pose(&self.odometry)
    }

    /// Forward speed (m/s).
    pub fn linear(&self) -> f64 {
        self.odometry.twist.twist.linear.x
    }

    /// Turn rate (rad/s, positive = left).
    pub fn angular(&self) -> f64 {
        self.odometry.twist.twist.angular.z
    }
}

/// Images larger than this are refused unless the link is told otherwise (about 16 MP).
pub const DEFAULT_MAX_IMAGE_PIXELS: u64 = 4096 * 4096;
/// Publishers count as present for this long after their last sample.
pub const PUBLISHER_WINDOW: Duration = Duration::from_secs(2);

/// How one subscribed topic is doing.
#[derive(Debug, Clone, PartialEq)]
pub struct TopicStatus {
    pub topic: String,
    pub key: String,
    pub messages: u64,
    /// Samples that could not be decoded, or were refused.
    pub rejected: u64,
    /// Time since the newest message; `None` if none arrived.
    pub last_message_age: Option<Duration>,
    /// Distinct publishers heard from within [`PUBLISHER_WINDOW`] (samples that name no publisher
    /// count as one).
    pub publishers: usize,
    /// Why the newest refused sample was refused, while it is recent.
    pub last_rejection: Option<String>,
    /// Whether the link needs it (camera, camera info, odometry) or uses it when it comes (depth).
    pub required: bool,
}

/// The link's view of the robot's topics.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ConnectionState {
    pub topics: Vec<TopicStatus>,
}

impl ConnectionState {
    /// Whether every required topic had a message within `max_age`.
    pub fn all_fresh(&self, max_age: Duration) -> bool {
        self.topics
            .iter()
            .filter(|t| t.required)
            .all(|t| t.last_message_age.is_some_and(|age| age <= max_age))
    }
}

/// Which camera topic the link subscribes to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FrameSource {
    /// `camera/image_raw/compressed` (JPEG): a fraction of the bandwidth, for robots on Wi-Fi.
    #[default]
    Compressed,
    /// `camera/image_raw`: no decoding, exact pixels.
    Raw,
}

/// Which message velocity commands are sent as.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum VelocityMessage {
    #[default]
    Twist,
    /// Nav2's stamped commands (`enable_stamped_cmd_vel`).
    TwistStamped,
}

/// Settings of a [`ZenohRobotLink`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LinkOptions {
    /// The robot's ROS namespace (`""` for none).
    pub namespace: String,
    pub style: KeyStyle,
    pub frames: FrameSource,
    pub velocity: VelocityMessage,
    /// The ROS node name this link appears as.
    pub node_name: String,
    /// Whose samples it takes and whom its commands reach.
    pub reach: crate::node::Reach,
    /// Camera images with more pixels than this are refused before decoding.
    pub max_image_pixels: u64,
}

impl Default for LinkOptions {
    fn default() -> Self {
        Self {
            namespace: String::new(),
            style: KeyStyle::Bridge,
            frames: FrameSource::Compressed,
            velocity: VelocityMessage::Twist,
            node_name: "mast3r_nav".to_string(),
            reach: crate::node::Reach::Network,
            max_image_pixels: DEFAULT_MAX_IMAGE_PIXELS,
        }
    }
}

/// A camera sample as received, not yet decoded to RGB.
#[derive(Debug)]
enum EncodedPixels {
    Compressed { format: String, data: Vec<u8> },
    Raw(Image),
}

#[derive(Debug)]
struct EncodedFrame {
    sequence: u64,
    header: Header,
    pixels: EncodedPixels,
    received_at: Instant,
}

#[derive(Debug, Default)]
struct FrameSlot {
    sequence: u64,
    newest: Option<Arc<EncodedFrame>>,
    decoded: Option<Arc<CameraFrame>>,
}

#[derive(Debug)]
struct TopicCounters {
    topic: String,
    key: String,
    messages: u64,
    rejected: u64,
    last: Option<Instant>,
    /// Publishers (see [`crate::node::sample_source`]; `None` for unnamed ones) and when each was
    /// last heard.
    sources: Vec<(Option<String>, Instant)>,
    last_rejection: Option<(String, Instant)>,
}

impl TopicCounters {
    fn heard(&mut self, source: Option<&str>, at: Instant) {
        self.sources
            .retain(|(_, seen)| at.saturating_duration_since(*seen) <= PUBLISHER_WINDOW);
        match self.sources.iter_mut().find(|(s, _)| s.as_deref() == source) {
            Some(entry) => entry.1 = at,
            None => self.sources.push((source.map(str::to_string), at)),
        }
    }

    fn publishers(&self, now: Instant) -> usize {
        self.sources
            .iter()
            .filter(|(_, seen)| now.saturating_duration_since(*seen) <= PUBLISHER_WINDOW)
            .count()
    }
}

#[derive(Debug)]
struct LinkState {
    frame: Mutex<FrameSlot>,
    frame_arrived: Condvar,
    frame_updates: watch::Sender<u64>,
    camera_info: Mutex<Option<CameraInfo>>,
    odometry: Mutex<Option<OdometryReading>>,
    /// The newest ground-truth poses by stamp ([`GROUND_TRUTHS_KEPT`]).
    ground_truth: Mutex<VecDeque<(Time, Isometry2<f64>)>>,
    /// The newest depth images by stamp ([`DEPTHS_KEPT`]), and whether each came aligned to the
    /// colour camera.
    depth: Mutex<VecDeque<(Time, bool, Arc<DepthImage>)>>,
    topics: Vec<Mutex<TopicCounters>>,
}

/// Ground-truth poses kept to pair with camera frames of the same stamp.
const GROUND_TRUTHS_KEPT: usize = 16;

/// Depth images kept to pair with camera frames of the same stamp.
const DEPTHS_KEPT: usize = 8;

const FRAMES: usize = 0;
const CAMERA_INFO: usize = 1;
const ODOMETRY: usize = 2;
const DEPTH: usize = 3;
const ALIGNED_DEPTH: usize = 4;
/// The topics the link needs; the rest (depth) it uses when they come.
const REQUIRED_TOPICS: usize = 3;

impl LinkState {
    /// Counts a sample; a malformed or refused one is logged (the first and then every hundredth)
    /// and dropped.
    fn count<T>(&self, index: usize, received: &Received<'_>, decoded: Result<T, String>) -> Option<T> {
        let mut c = lock(self.topics.get(index)?);
        c.heard(received.source.as_deref(), received.received_at);
        match decoded {
            Ok(value) => {
                c.messages += 1;
                c.last = Some(received.received_at);
                Some(value)
            }
            Err(error) => {
                c.rejected += 1;
                if c.rejected % 100 == 1 {
                    warn!(topic = %c.topic, rejected = c.rejected, "dropping a message: {error}");
                }
                c.last_rejection = Some((error, received.received_at));
                None
            }
        }
    }

    fn store_frame(&self, header: Header, pixels: EncodedPixels, received_at: Instant) {
        let sequence = {
            let mut slot = lock(&self.frame);
            slot.sequence += 1;
            slot.newest = Some(Arc::new(EncodedFrame {
                sequence: slot.sequence,
                header,
                pixels,
                received_at,
            }));
            slot.sequence
        };
        self.frame_arrived.notify_all();
        self.frame_updates.send_replace(sequence);
    }
}

/// A robot reached over zenoh, on its standard ROS 2 topics.
#[derive(Debug)]
pub struct ZenohRobotLink {
    state: Arc<LinkState>,
    command: TopicPublisher,
    velocity: VelocityMessage,
    topics: RobotTopics,
    _subscriptions: Vec<TopicSubscription>,
    // Declared last so that its token outlives the endpoints' tokens.
    _node: RosNode,
}

impl ZenohRobotLink {
    /// Subscribes to the robot's camera, camera info and odometry and declares its `cmd_vel` publisher.
    pub fn open(session: &zenoh::Session, options: LinkOptions) -> Result<Self, RobotError> {
        let topics = RobotTopics::new(&options.namespace)?;
        let node = RosNode::new(session, options.style, &options.namespace, &options.node_name)?;
        let (frame_topic, frame_type) = match options.frames {
            FrameSource::Compressed => (&topics.image_compressed, MessageType::of::<CompressedImage>()),
            FrameSource::Raw => (&topics.image_raw, MessageType::of::<Image>()),
        };
        let keyed = |topic: &TopicName, ty| crate::keys::subscription_key(options.style, topic, ty);
        let counters = [
            (frame_topic, keyed(frame_topic, frame_type)),
            (
                &topics.camera_info,
                keyed(&topics.camera_info, MessageType::of::<CameraInfo>()),
            ),
            (&topics.odom, keyed(&topics.odom, MessageType::of::<Odometry>())),
            (
                &topics.depth_image,
                keyed(&topics.depth_image, MessageType::of::<Image>()),
            ),
            (
                &topics.aligned_depth,
                keyed(&topics.aligned_depth, MessageType::of::<Image>()),
            ),
        ];
        let state = Arc::new(LinkState {
            frame: Mutex::new(FrameSlot::default()),
            frame_arrived: Condvar::new(),
            frame_updates: watch::Sender::new(0),
            camera_info: Mutex::new(None),
            odometry: Mutex::new(None),
            ground_truth: Mutex::default(),
            depth: Mutex::default(),
            topics: counters
                .into_iter()
                .map(|(topic, key)| {
                    Mutex::new(TopicCounters {
                        topic: topic.to_string(),
                        key,
                        messages: 0,
                        rejected: 0,
                        last: None,
                        sources: Vec::new(),
                        last_rejection: None,
                    })
                })
                .collect(),
        });

        let node = node.with_reach(options.reach);
        let max_pixels = options.max_image_pixels;
        let mut subscriptions = Vec::new();
        let s = state.clone();
        subscriptions.push(match options.frames {
            FrameSource::Compressed => {
                node.subscribe(frame_topic, frame_type, Qos::SENSOR_DATA, move |r| {
                    let decoded = CompressedImage::from_cdr(&r.payload)
                        .map_err(|e| e.to_string())
                        .and_then(|m| check_compressed(&m, max_pixels).map(|()| m));
                    if let Some(m) = s.count(FRAMES, &r, decoded) {
                        let pixels = EncodedPixels::Compressed {
                            format: m.format,
                            data: m.data,
                        };
                        s.store_frame(m.header, pixels, r.received_at);
                    }
                })?
            }
            FrameSource::Raw => node.subscribe(frame_topic, frame_type, Qos::SENSOR_DATA, move |r| {
                let decoded = Image::from_cdr(&r.payload)
                    .map_err(|e| e.to_string())
                    .and_then(|m| check_size(m.width, m.height, max_pixels).map(|()| m));
                if let Some(m) = s.count(FRAMES, &r, decoded) {
                    s.store_frame(m.header.clone(), EncodedPixels::Raw(m), r.received_at);
                }
            })?,
        });
        let s = state.clone();
        subscriptions.push(node.subscribe(
            &topics.camera_info,
            MessageType::of::<CameraInfo>(),
            Qos::DEFAULT,
            move |r: Received<'_>| {
                let decoded = CameraInfo::from_cdr(&r.payload).map_err(|e| e.to_string());
                if let Some(info) = s.count(CAMERA_INFO, &r, decoded) {
                    *lock(&s.camera_info) = Some(info);
                }
            },
        )?);
        let s = state.clone();
        subscriptions.push(node.subscribe(
            &topics.odom,
            MessageType::of::<Odometry>(),
            Qos::DEFAULT,
            move |r: Received<'_>| {
                let decoded = Odometry::from_cdr(&r.payload)
                    .map_err(|e| e.to_string())
                    .and_then(|o| check_odometry(&o).map(|()| o));
                if let Some(odometry) = s.count(ODOMETRY, &r, decoded) {
                    *lock(&s.odometry) = Some(OdometryReading {
                        odometry,
                        received_at: r.received_at,
                    });
                }
            },
        )?);
        // A simulator's ground truth (not counted among the robot's topics: real robots have none).
        let s = state.clone();
        subscriptions.push(node.subscribe(
            &topics.ground_truth,
            MessageType::of::<Odometry>(),
            Qos::DEFAULT,
            move |r: Received<'_>| {
                match Odometry::from_cdr(&r.payload)
                    .map_err(|e| e.to_string())
                    .and_then(|o| check_odometry(&o).map(|()| o))
                {
                    Ok(o) => {
                        let mut kept = lock(&s.ground_truth);
                        kept.push_back((o.header.stamp, planar_pose(&o)));
                        while kept.len() > GROUND_TRUTHS_KEPT {
                            kept.pop_front();
                        }
                    }
                    Err(e) => tracing::debug!("ground truth refused: {e}"),
                }
            },
        )?);
        for (index, topic, aligned) in [
            (DEPTH, &topics.depth_image, false),
            (ALIGNED_DEPTH, &topics.aligned_depth, true),
        ] {
            let s = state.clone();
            subscriptions.push(node.subscribe(
                topic,
                MessageType::of::<Image>(),
                Qos::SENSOR_DATA,
                move |r: Received<'_>| {
                    let decoded = Image::from_cdr(&r.payload)
                        .map_err(|e| e.to_string())
                        .and_then(|m| {
                            check_size(m.width, m.height, max_pixels)?;
                            Ok((m.header.stamp, depth_from_image(&m)?))
                        });
                    if let Some((stamp, depth)) = s.count(index, &r, decoded) {
                        let mut kept = lock(&s.depth);
                        kept.push_back((stamp, aligned, Arc::new(depth)));
                        while kept.len() > DEPTHS_KEPT {
                            kept.pop_front();
                        }
                    }
                },
            )?);
        }
        let command_type = match options.velocity {
            VelocityMessage::Twist => MessageType::of::<Twist>(),
            VelocityMessage::TwistStamped => MessageType::of::<TwistStamped>(),
        };
        let command = node.publisher(&topics.cmd_vel, command_type, Qos::DEFAULT, Delivery::Urgent)?;
        Ok(Self {
            state,
            command,
            velocity: options.velocity,
            topics,
            _subscriptions: subscriptions,
            _node: node,
        })
    }

    pub fn topics(&self) -> &RobotTopics {
        &self.topics
    }

    /// The key velocity commands are published on.
    pub fn command_key(&self) -> &str {
        self.command.key()
    }

    /// The sequence number of the newest frame received (0: none yet). Cheap: nothing is decoded.
    pub fn frame_sequence(&self) -> u64 {
        lock(&self.state.frame).sequence
    }

    /// Changes to the newest frame's sequence number, for async consumers.
    pub fn frame_updates(&self) -> watch::Receiver<u64> {
        self.state.frame_updates.subscribe()
    }

    /// Blocks until a frame newer than `newer_than` has arrived (or `timeout` passes), then
    /// returns the newest frame.
    pub fn wait_for_frame(
        &self,
        newer_than: u64,
        timeout: Duration,
    ) -> Result<Option<Arc<CameraFrame>>, RobotError> {
        let deadline = Instant::now() + timeout;
        let mut slot = lock(&self.state.frame);
        while slot.sequence <= newer_than {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Ok(None);
            }
            slot = self
                .state
                .frame_arrived
                .wait_timeout(slot, left)
                .map(|(guard, _)| guard)
                .unwrap_or_else(|poisoned| poisoned.into_inner().0);
        }
        drop(slot);
        self.latest_frame()
    }

    /// The newest camera info, if any arrived.
    pub fn camera_info(&self) -> Option<CameraInfo> {
        lock(&self.state.camera_info).clone()
    }
}

impl RobotLink for ZenohRobotLink {
    fn latest_frame(&self) -> Result<Option<Arc<CameraFrame>>, RobotError> {
        let newest = {
            let slot = lock(&self.state.frame);
            match (&slot.newest, &slot.decoded) {
                (None, _) => return Ok(None),
                (Some(n), Some(d)) if d.sequence == n.sequence => return Ok(Some(d.clone())),
                (Some(n), _) => n.clone(),
            }
        };
        // Decoded outside the lock, so that newer frames keep arriving meanwhile.
        let (width, height, rgb) = decode_pixels(&newest.pixels).map_err(|reason| RobotError::Image {
            topic: lock(&self.state.topics[FRAMES]).topic.clone(),
            reason,
        })?;
        let intrinsics = lock(&self.state.camera_info)
            .as_ref()
            .filter(|info| info.width == width && info.height == height)
            .and_then(CameraIntrinsics::from_camera_info);
        let ground_truth = lock(&self.state.ground_truth)
            .iter()
            .rev()
            .find(|(stamp, _)| *stamp == newest.header.stamp)
            .map(|(_, pose)| *pose);
        let depth = registered_depth(&lock(&self.state.depth), &newest.header.stamp, width, height);
        let frame = Arc::new(CameraFrame {
            sequence: newest.sequence,
            header: newest.header.clone(),
            width,
            height,
            rgb,
            intrinsics,
            depth,
            ground_truth,
            received_at: newest.received_at,
        });
        let mut slot = lock(&self.state.frame);
        let newer_cached = slot.decoded.as_ref().is_some_and(|d| d.sequence > frame.sequence);
        if !newer_cached {
            slot.decoded = Some(frame.clone());
        }
        Ok(Some(frame))
    }

    fn odometry(&self) -> Option<OdometryReading> {
        lock(&self.state.odometry).clone()
    }

    fn send_velocity(&self, command: VelocityCommand) -> Result<(), RobotError> {
        let twist = Twist::planar(command.linear, command.angular);
        match self.velocity {
            VelocityMessage::Twist => self.command.put(&twist),
            VelocityMessage::TwistStamped => self.command.put(&TwistStamped {
                header: Header {
                    stamp: Time::now(),
                    frame_id: "base_link".to_string(),
                },
                twist,
            }),
        }
    }

    fn connection(&self) -> ConnectionState {
        let now = Instant::now();
        ConnectionState {
            topics: self
                .state
                .topics
                .iter()
                .enumerate()
                .map(|(index, c)| {
                    let c = lock(c);
                    TopicStatus {
                        required: index < REQUIRED_TOPICS,
                        topic: c.topic.clone(),
                        key: c.key.clone(),
                        messages: c.messages,
                        rejected: c.rejected,
                        last_message_age: c.last.map(|t| now.saturating_duration_since(t)),
                        publishers: c.publishers(now),
                        last_rejection: c
                            .last_rejection
                            .as_ref()
                            .filter(|(_, at)| now.saturating_duration_since(*at) <= REJECTION_SHOWN)
                            .map(|(why, _)| why.clone()),
                    }
                })
                .collect(),
        }
    }
}

/// The depth image of the colour frame stamped `stamp`, of its size: the aligned one if both came.
fn registered_depth(
    kept: &VecDeque<(Time, bool, Arc<DepthImage>)>,
    stamp: &Time,
    width: u32,
    height: u32,
) -> Option<Arc<DepthImage>> {
    let size = ImageSize::new(width, height);
    kept.iter()
        .filter(|(t, _, d)| t == stamp && d.size() == size)
        .max_by_key(|(_, aligned, _)| *aligned)
        .map(|(_, _, depth)| depth.clone())
}

/// A refusal stays in the topic's status this long after the last refused sample.
const REJECTION_SHOWN: Duration = Duration::from_secs(10);

/// Refuses an image of more than `max` pixels.
fn check_size(width: u32, height: u32, max: u64) -> Result<(), String> {
    let pixels = u64::from(width) * u64::from(height);
    if pixels > max {
        return Err(format!(
            "a {width}x{height} image ({pixels} pixels) is larger than the limit of {max} pixels (--max-image-pixels)"
        ));
    }
    Ok(())
}

/// Reads a compressed image's size from its header (nothing is decoded) and refuses it past `max`.
fn check_compressed(image: &CompressedImage, max: u64) -> Result<(), String> {
    let reader = image::ImageReader::new(std::io::Cursor::new(&image.data))
        .with_guessed_format()
        .map_err(|e| format!("cannot read the {:?} image: {e}", image.format))?;
    let (width, height) = reader
        .into_dimensions()
        .map_err(|e| format!("cannot read the {:?} image's size: {e}", image.format))?;
    check_size(width, height, max)
}

/// Refuses odometry with NaN or infinite values (they would reach the planner and the dashboard).
fn check_odometry(o: &Odometry) -> Result<(), String> {
    let p = &o.pose.pose;
    let t = &o.twist.twist;
    let values = [
        p.position.x,
        p.position.y,
        p.position.z,
        p.orientation.x,
        p.orientation.y,
        p.orientation.z,
        p.orientation.w,
        t.linear.x,
        t.linear.y,
        t.linear.z,
        t.angular.x,
        t.angular.y,
        t.angular.z,
    ];
    if values.iter().any(|v| !v.is_finite()) {
        return Err("odometry with NaN or infinite values refused".to_string());
    }
    Ok(())
}

/// RGB pixels of a received image, or why they cannot be had.
fn decode_pixels(pixels: &EncodedPixels) -> Result<(u32, u32, Vec<u8>), String> {
    match pixels {
        EncodedPixels::Compressed { format, data } => {
            let image = image::load_from_memory(data)
                .map_err(|e| format!("cannot decode the {format:?} image: {e}"))?
                .to_rgb8();
            let (width, height) = image.dimensions();
            Ok((width, height, image.into_raw()))
        }
        EncodedPixels::Raw(image) => raw_to_rgb(image).map(|rgb| (image.width, image.height, rgb)),
    }
}

/// Converts the 8-bit encodings cameras commonly send to RGB.
pub fn raw_to_rgb(image: &Image) -> Result<Vec<u8>, String> {
    let channels = match image.encoding.as_str() {
        "rgb8" | "bgr8" => 3,
        "rgba8" | "bgra8" => 4,
        "mono8" | "8UC1" => 1,
        other => return Err(format!("unsupported image encoding {other:?}")),
    };
    let rows = image.rows(channels, "image")?;
    let mut rgb = Vec::with_capacity(image.width as usize * image.height as usize * 3);
    for line in rows {
        for px in line.chunks_exact(channels) {
            match image.encoding.as_str() {
                "rgb8" | "rgba8" => rgb.extend_from_slice(&px[..3]),
                "bgr8" | "bgra8" => rgb.extend_from_slice(&[px[2], px[1], px[0]]),
                _ => rgb.extend_from_slice(&[px[0], px[0], px[0]]),
            }
        }
    }
    Ok(rgb)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(encoding: &str, width: u32, step: u32, data: Vec<u8>) -> Image {
        Image {
            height: 1,
            width,
            encoding: encoding.into(),
            step,
            data,
            ..Image::default()
        }
    }

    #[test]
    fn raw_encodings_become_rgb() {
        assert_eq!(
            raw_to_rgb(&image("bgr8", 2, 6, vec![1, 2, 3, 4, 5, 6])).unwrap(),
            vec![3, 2, 1, 6, 5, 4]
        );
        assert_eq!(
            raw_to_rgb(&image("rgba8", 1, 4, vec![1, 2, 3, 4])).unwrap(),
            vec![1, 2, 3]
        );
        assert_eq!(
            raw_to_rgb(&image("mono8", 2, 4, vec![7, 8, 0, 0])).unwrap(),
            vec![7, 7, 7, 8, 8, 8]
        );
        assert!(raw_to_rgb(&image("rgb8", 2, 6, vec![1, 2, 3])).is_err());
        assert!(raw_to_rgb(&image("rgb8", 2, 3, vec![0; 6])).is_err());
        assert!(raw_to_rgb(&image("yuv422", 1, 2, vec![0; 2])).is_err());
        assert!(raw_to_rgb(&image("rgb8", u32::MAX, u32::MAX, vec![])).is_err());
    }

    #[test]
    fn images_past_the_limit_are_refused_from_their_header() {
        let mut png = Vec::new();
        image::ImageEncoder::write_image(
            image::codecs::png::PngEncoder::new(&mut png),
            &[0u8; 4 * 3 * 3],
            4,
            3,
            image::ExtendedColorType::Rgb8,
        )
        .unwrap();
        let image = CompressedImage {
            format: "png".into(),
            data: png,
            ..CompressedImage::default()
        };
        assert!(check_compressed(&image, 12).is_ok());
        let refused = check_compressed(&image, 11).unwrap_err();
        assert!(
            refused.contains("4x3") && refused.contains("larger than the limit"),
            "{refused}"
        );
        let garbage = CompressedImage {
            data: vec![1, 2, 3],
            ..image
        };
        assert!(check_compressed(&garbage, 1 << 20).is_err());
        assert!(check_size(u32::MAX, u32::MAX, u64::MAX).is_ok(), "no overflow");
        assert!(check_size(6000, 6000, DEFAULT_MAX_IMAGE_PIXELS).is_err());
    }

    #[test]
    fn odometry_with_nan_is_refused() {
        let mut o = Odometry::default();
        assert!(check_odometry(&o).is_ok());
        o.twist.twist.angular.z = f64::INFINITY;
        assert!(check_odometry(&o).is_err());
        o.twist.twist.angular.z = 0.0;
        o.pose.pose.orientation.w = f64::NAN;
        assert!(check_odometry(&o).unwrap_err().contains("NaN"));
    }

    #[test]
    fn publishers_are_counted_within_the_window() {
        let mut c = TopicCounters {
            topic: "/odom".into(),
            key: "odom".into(),
            messages: 0,
            rejected: 0,
            last: None,
            sources: Vec::new(),
            last_rejection: None,
        };
        let t0 = Instant::now();
        c.heard(Some("zid:a"), t0);
        c.heard(Some("zid:a"), t0 + Duration::from_millis(100));
        assert_eq!(c.publishers(t0 + Duration::from_millis(100)), 1);
        c.heard(Some("zid:b"), t0 + Duration::from_millis(200));
        c.heard(None, t0 + Duration::from_millis(300));
        assert_eq!(
            c.publishers(t0 + Duration::from_millis(300)),
            3,
            "unnamed samples count as one"
        );
        // Publishers gone quiet drop out of the count.
        let later = t0 + Duration::from_millis(300) + PUBLISHER_WINDOW + Duration::from_millis(1);
        c.heard(Some("zid:a"), later);
        assert_eq!(c.publishers(later), 1);
    }

    #[test]
    fn a_frame_takes_the_depth_of_its_stamp_and_size_the_aligned_one_first() {
        let depth = |w: u32, z: f32| {
            Arc::new(DepthImage::from_metres(ImageSize::new(w, 2), vec![z; 2 * w as usize]).unwrap())
        };
        let (t1, t2) = (Time::from_nanoseconds(1), Time::from_nanoseconds(2));
        let kept: VecDeque<_> = [
            (t1, false, depth(4, 1.0)),
            (t1, true, depth(4, 2.0)),
            (t1, false, depth(4, 3.0)),
            (t2, false, depth(4, 4.0)),
            (t2, true, depth(8, 5.0)),
        ]
        .into();
        let at = |stamp: &Time, w: u32| registered_depth(&kept, stamp, w, 2).map(|d| d.metres()[0]);
        assert_eq!(at(&t1, 4), Some(2.0), "aligned wins");
        assert_eq!(
            at(&t2, 4),
            Some(4.0),
            "an aligned image of another size does not fit"
        );
        assert_eq!(at(&t2, 8), Some(5.0));
        assert_eq!(at(&Time::from_nanoseconds(3), 4), None, "no depth of that stamp");
    }

    #[test]
    fn intrinsics_come_from_k() {
        let info = CameraInfo::pinhole(Header::default(), 320, 240, 92.4, 159.5, 119.5);
        let k = CameraIntrinsics::from_camera_info(&info).unwrap();
        assert_eq!((k.fx, k.fy, k.cx, k.cy, k.width), (92.4, 92.4, 159.5, 119.5, 320));
        assert_eq!(CameraIntrinsics::from_camera_info(&CameraInfo::default()), None);
    }
}
