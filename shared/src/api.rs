//! The server's REST and WebSocket messages (`/api/v1`).
//!
//! Every type derives [`schemars::JsonSchema`]: the server's OpenAPI document is generated from
//! these definitions, so the document and the wire format are one thing.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::StageSeconds;

/// Every error response: a stable machine-readable code and a sentence for people.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ApiErrorBody {
    /// `bad_request`, `not_found`, `conflict`, `unauthorized`, `forbidden`, `too_large`, `internal`.
    pub error: String,
    pub reason: String,
}

/// `GET /api/v1/health`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Health {
    /// `ok` while the server runs.
    pub status: String,
    pub version: String,
    pub uptime_seconds: f64,
    /// Whether control actions need a token (the server listens beyond loopback).
    pub token_required: bool,
}

/// A robot the server drives.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct RobotInfo {
    pub id: String,
    /// `simulated` (the built-in simulator) or `zenoh` (any robot on the ROS 2 topics).
    pub kind: String,
    /// Every subscribed topic had a message within the last second.
    pub connected: bool,
    pub topics: Vec<TopicInfo>,
    /// Camera size of the newest frame.
    pub camera: Option<ImageSize>,
    /// Pinhole intrinsics `[fx, fy, cx, cy]` (pixels) from the camera info, if calibrated.
    pub intrinsics: Option<[f64; 4]>,
    /// Height of the camera above the floor (metres), when known (the simulator's).
    pub camera_height: Option<f64>,
    /// Odometry pose `[x, y, yaw]` (metres, radians; REP 103) and velocity `[linear, angular]`.
    pub odometry: Option<Odometry>,
    /// The simulated scene (`procedural:SEED:SIZE` or a mesh path) when simulated.
    pub scene: Option<String>,
    /// What is wrong with the robot's data now (two publishers on a topic, refused images or
    /// odometry); the dashboard shows them in red.
    pub warnings: Vec<String>,
}

/// Width and height in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct ImageSize {
    pub width: u32,
    pub height: u32,
}

/// Odometry as the robot reports it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Odometry {
    pub pose: [f64; 3],
    pub velocity: [f64; 2],
}

/// One subscribed robot topic.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct TopicInfo {
    pub topic: String,
    pub messages: u64,
    pub rejected: u64,
    /// Seconds since the newest message; `null` when none arrived.
    pub age_seconds: Option<f64>,
    /// Publishers heard on it in the last 2 s: more than one means two robots' data would mix.
    pub publishers: u32,
    /// Whether the robot must send it (camera, camera info, odometry); depth is used when it
    /// comes.
    #[serde(default = "required_by_default")]
    pub required: bool,
}

fn required_by_default() -> bool {
    true
}

/// A velocity command: forward m/s, turn rad/s (positive left).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Velocity {
    pub linear: f64,
    pub angular: f64,
}

impl Velocity {
    /// Standing still.
    pub const ZERO: Self = Self {
        linear: 0.0,
        angular: 0.0,
    };

    /// The velocity of a command given per step (metres and radians) to a robot stepping
    /// `rate_hz` times a second. Exact for whole or half rates: an `f32` times such a rate is an
    /// `f64` with no rounding, so [`Self::per_step`] gives the same step back.
    pub fn from_step(linear: f32, angular: f32, rate_hz: f64) -> Self {
        Self {
            linear: f64::from(linear) * rate_hz,
            angular: f64::from(angular) * rate_hz,
        }
    }

    /// The distance and turn of one step at `rate_hz` (the inverse of [`Self::from_step`]).
    pub fn per_step(&self, rate_hz: f64) -> (f32, f32) {
        ((self.linear / rate_hz) as f32, (self.angular / rate_hz) as f32)
    }
}

/// `POST /api/v1/estop`: engage (anyone may) or release (the lease holder).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct EstopRequest {
    pub engaged: bool,
}

/// Who moves the robot right now.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ControlMode {
    /// Nothing commands the robot (it has been sent zero velocity).
    Idle,
    Teleop,
    Autonomy,
    /// The emergency stop is latched: zero velocity until released.
    Estop,
}

/// `GET /api/v1/control`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ControlStatus {
    pub mode: ControlMode,
    pub estop: bool,
    /// The name of the operator holding the control lease, if any.
    pub lease_holder: Option<String>,
    /// Seconds since the holder's last input (the lease lapses at `lease_timeout_seconds`).
    pub lease_idle_seconds: Option<f64>,
    pub lease_timeout_seconds: f64,
    /// Another operator's request for control, waiting for the holder's answer.
    pub request: Option<ControlRequest>,
    /// The command sent last.
    pub command: Velocity,
    /// Commands sent to the robot so far.
    pub commands_sent: u64,
}

/// A request for control: granted by the holder, or when the holder has not answered in time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ControlRequest {
    /// Who asks.
    pub from: String,
    /// Until the request is granted without an answer.
    pub seconds_left: f64,
}

/// A teach recording.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Recording {
    pub id: i64,
    pub name: String,
    /// `recording`, `stopped` or `interrupted` (the server stopped while recording).
    pub state: String,
    pub frames: u64,
    /// Metres driven between the stored frames.
    pub route_length: f64,
    pub started_at: f64,
    pub stopped_at: Option<f64>,
    pub camera: Option<ImageSize>,
    pub simulated: bool,
    /// Why the recording stopped by itself (disk full, data folder gone, a second publisher on a
    /// robot topic), when it did.
    pub note: Option<String>,
}

/// `POST /api/v1/recordings`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct StartRecording {
    #[serde(default)]
    pub name: Option<String>,
}

/// One stored frame of a recording.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct RecordedFrame {
    pub index: u32,
    pub stamp: f64,
    /// Odometry pose `[x, y, yaw]` when the frame was stored.
    pub odometry: [f64; 3],
    /// The simulator's ground-truth floor-plan pose `[x, z, yaw]` (simulated robots only).
    pub world: Option<[f32; 3]>,
}

/// `POST /api/v1/maps`: build a map from a recording (a background job).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct BuildMapRequest {
    pub recording: i64,
    #[serde(default)]
    pub name: Option<String>,
    /// `emst` (default), `delaunay` or `exhaustive`.
    #[serde(default)]
    pub intra: Option<String>,
    /// Keep every N-th correspondence (default 10).
    #[serde(default)]
    pub subsample: Option<u32>,
    /// What matches the frames (default: the `matcher` setting).
    #[serde(default)]
    pub matcher: Option<MapMatcher>,
}

/// A built map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct MapInfo {
    pub id: i64,
    pub name: String,
    pub recording: i64,
    pub created_at: f64,
    pub frames: u32,
    pub nodes: u64,
    pub edges: u64,
    pub bytes: u64,
    pub camera: ImageSize,
    /// What matched its frames.
    pub matcher: MapMatcher,
    pub seconds: StageSeconds,
}

/// A background job (map builds).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Job {
    pub id: i64,
    /// `build_map`.
    pub kind: String,
    /// `queued`, `running`, `done`, `failed` or `cancelled`.
    pub state: String,
    /// 0 to 1.
    pub progress: f64,
    /// What the job is doing, or why it failed.
    pub message: String,
    pub recording: i64,
    /// The map it made, once done.
    pub map: Option<i64>,
    pub created_at: f64,
    pub finished_at: Option<f64>,
}

/// `POST /api/v1/maps/{id}/goals`: the operator clicked pixel `(x, y)` of map frame `frame`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct GoalRequest {
    pub frame: u32,
    pub x: u32,
    pub y: u32,
    #[serde(default)]
    pub name: Option<String>,
}

/// A goal: the clicked object's region in one map frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct GoalInfo {
    pub id: i64,
    pub map: i64,
    pub name: String,
    pub frame: u32,
    /// The clicked pixel.
    pub click: [u32; 2],
    /// Pixels in the region.
    pub pixels: u64,
    /// Region bounds `[x_min, y_min, x_max, y_max]` (inclusive).
    pub bbox: [u32; 4],
    /// `object` (the clicked object's pixels) or `disc` (pixels near the click).
    pub region: String,
    /// Map nodes that can reach the goal.
    pub reachable_nodes: u64,
    pub created_at: f64,
}

/// `POST /api/v1/navigation/start`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct StartNavigation {
    pub goal: i64,
}

/// The navigation loop's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum NavigationState {
    Idle,
    Running,
    Paused,
    /// Stopped at the goal.
    Reached,
    /// Stopped by an error (see `message`).
    Failed,
    Stopped,
}

/// `GET /api/v1/navigation`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct NavigationStatus {
    pub state: NavigationState,
    pub map: Option<i64>,
    pub goal: Option<i64>,
    /// The goal's name.
    pub goal_name: Option<String>,
    /// Frames processed since start.
    pub frames: u64,
    /// Estimated metres to the goal from the latest view.
    pub cost_to_go: Option<f64>,
    /// The map frame the latest costmap came through (Eq. 4).
    pub reference_frame: Option<u32>,
    /// The latest predicted waypoints `[x forward, y left, cos, sin]` (0.2 m units, robot frame).
    pub waypoints: Vec<[f32; 4]>,
    /// The command the loop asked for last.
    pub command: Velocity,
    /// Seconds per stage of the latest frame.
    pub timings: StageSeconds,
    /// The largest finite cost of the latest costmap (the top of its colour legend, metres).
    pub costmap_max: Option<f64>,
    /// Frames per second over the last few seconds.
    pub rate_hz: f64,
    pub message: String,
}

/// One point of `GET /api/v1/navigation/history`: the estimated cost to go (metres) of the frame
/// taken at `t` (Unix seconds).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct CostSample {
    pub t: f64,
    pub cost: f64,
}

/// `GET|PUT /api/v1/settings`. A `PUT` may send any subset of the fields.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Settings {
    /// A frame is recorded after this much driving (metres) ...
    pub record_distance: f64,
    /// ... or this much turning (degrees).
    pub record_angle_degrees: f64,
    /// Teleop and autonomy speed limits (m/s, rad/s).
    pub max_linear: f64,
    pub max_angular: f64,
    /// Navigation stops when the estimated cost to go is below this (metres).
    pub goal_tolerance: f64,
    /// What the navigation loop drives with.
    pub controller: NavController,
    /// The control lease lapses after this many seconds without its holder's input.
    #[serde(default = "default_lease_timeout")]
    pub lease_timeout_seconds: f64,
    /// What new maps are built with (their localisation follows the map's matcher).
    #[serde(default)]
    pub matcher: MapMatcher,
}

fn default_lease_timeout() -> f64 {
    30.0
}

/// `PUT /api/v1/settings`: the fields to change.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SettingsPatch {
    pub record_distance: Option<f64>,
    pub record_angle_degrees: Option<f64>,
    pub max_linear: Option<f64>,
    pub max_angular: Option<f64>,
    pub goal_tolerance: Option<f64>,
    pub controller: Option<NavController>,
    pub lease_timeout_seconds: Option<f64>,
    pub matcher: Option<MapMatcher>,
}

/// What matches a map's frames, and then localises the robot on the map.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, JsonSchema)]
pub enum MapMatcher {
    /// The simulator's oracle: true geometry (simulated recordings only).
    #[serde(rename = "oracle")]
    Oracle,
    /// The RGB-D matcher: features, the depth's geometry and a dense warp (a camera with
    /// registered depth). The default: it needs no privileged information and no weights.
    #[default]
    #[serde(rename = "rgbd")]
    Rgbd,
    /// MASt3R on the colour images (the server needs `--mast3r-weights`).
    #[serde(rename = "mast3r")]
    Mast3r,
}

impl MapMatcher {
    pub const ALL: [MapMatcher; 3] = [MapMatcher::Oracle, MapMatcher::Rgbd, MapMatcher::Mast3r];

    /// The name on the wire and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Oracle => "oracle",
            Self::Rgbd => "rgbd",
            Self::Mast3r => "mast3r",
        }
    }
}

impl std::fmt::Display for MapMatcher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for MapMatcher {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| format!("unknown matcher {s:?} (oracle, rgbd or mast3r)"))
    }
}

/// The controllers the navigation loop drives with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, JsonSchema)]
pub enum NavController {
    /// PixelReact: the shipped network on the WayPixel costmap (the default).
    #[default]
    #[serde(rename = "pixelreact")]
    PixelReact,
    /// Steer toward the image columns of lowest cost (no learning).
    #[serde(rename = "analytic")]
    Analytic,
}

impl NavController {
    /// The name on the wire (and of the method in `mast3r-nav eval`).
    pub fn name(self) -> &'static str {
        match self {
            Self::PixelReact => "pixelreact",
            Self::Analytic => "analytic",
        }
    }
}

impl std::fmt::Display for NavController {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// `POST /api/v1/sim/reset`: put the simulated robot somewhere (default: where it started).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SimReset {
    /// World pose `[x, z, yaw]` of the simulator's floor plan; `null` for the start pose.
    #[serde(default)]
    pub pose: Option<[f32; 3]>,
}

/// The simulated robot's ground truth (only the simulator knows it).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct SimPose {
    /// `[x, z, yaw]` on the floor plan.
    pub pose: [f32; 3],
    pub start: [f32; 3],
    /// Floor-plan position `[x, z]` of the goal being navigated to.
    pub goal: Option<[f32; 2]>,
}

/// `GET /api/v1/sim/floorplan`: how the floor-plan image (`/api/v1/sim/floorplan.png`) maps to
/// the floor: pixel = (point − origin) × pixels_per_metre, x right and z down.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct FloorPlanInfo {
    pub width: u32,
    pub height: u32,
    pub origin: [f32; 2],
    pub pixels_per_metre: f32,
}

/// Messages the server sends on `/api/v1/ws` as JSON text. Images come as binary messages (see
/// [`BinaryKind`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ServerMessage {
    /// Sent first: this connection's operator id (issued by the server, secret to this
    /// connection: send it as `X-Client-Id` to act as this operator over REST) and name.
    Hello {
        client: String,
        name: String,
        version: String,
    },
    /// About 10 times a second.
    State(Box<LiveState>),
    Job {
        job: Job,
    },
    /// Something an operator should see (recording stopped, goal reached, errors).
    Event {
        level: String,
        message: String,
    },
    /// The reply to a client message that could not be applied.
    Error {
        reason: String,
    },
}

/// Everything a dashboard shows that changes continuously.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct LiveState {
    pub control: ControlStatus,
    pub navigation: NavigationStatus,
    /// The running recording, if any.
    pub recording: Option<Recording>,
    pub robot: RobotInfo,
    pub sim: Option<SimPose>,
    /// Where the per-frame costmaps are computed.
    pub compute: ComputeStatus,
    /// The data folder's disk.
    pub storage: StorageStatus,
    /// This connection's operator.
    pub you: Option<OperatorView>,
    /// Seconds since the Unix epoch when the server made this message (a heartbeat).
    pub server_time: f64,
}

/// What one operator sees of itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct OperatorView {
    pub name: String,
    /// Whether this operator holds the control lease.
    pub holds_lease: bool,
    /// Whether another operator asks this one (the holder) for control.
    pub asked: bool,
}

/// The data folder's disk.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct StorageStatus {
    /// Bytes free (`null` if the system cannot tell).
    pub free_bytes: Option<u64>,
    /// Recordings refuse to start below this.
    pub min_free_bytes: u64,
    /// Why writing is refused now, if it is (disk full, data folder gone).
    pub problem: Option<String>,
}

/// The compute backend in use (`--compute`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ComputeStatus {
    /// `gpu` or `cpu`.
    pub backend: String,
    /// The GPU adapter, or why the CPU (not chosen, no GPU, or the GPU failed).
    pub description: String,
    /// Where MASt3R runs (`--mast3r-device`: the CPU, or a GPU through wgpu with its adapter);
    /// `null` when no MASt3R weights were loaded.
    #[serde(default)]
    pub mast3r: Option<String>,
}

/// Messages a client sends on `/api/v1/ws` (JSON text).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum ClientMessage {
    /// Drive; repeat at a steady rate (the watchdog stops the robot 250 ms after the last one).
    Teleop {
        linear: f64,
        angular: f64,
    },
    Estop {
        engaged: bool,
    },
    /// Take the control lease if it is free.
    Acquire {},
    /// Give the lease up (or withdraw a request).
    Release {},
    /// Ask for control: taken at once when free, else the holder is asked.
    Request {},
    /// The holder's answer to a request for control.
    Answer {
        grant: bool,
    },
}

/// The first byte of a binary WebSocket message; then a little-endian u64 sequence number, a
/// little-endian f64 capture time (seconds since the Unix epoch: when the camera took the frame the
/// image shows), then the image file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[repr(u8)]
pub enum BinaryKind {
    /// The camera frame, JPEG.
    Camera = 1,
    /// The WayPixel costmap, colour-mapped PNG (transparent where unreachable).
    Costmap = 2,
}

impl BinaryKind {
    pub fn from_byte(byte: u8) -> Option<Self> {
        match byte {
            1 => Some(Self::Camera),
            2 => Some(Self::Costmap),
            _ => None,
        }
    }

    /// Bytes before the payload.
    pub const HEADER: usize = 17;

    /// `[kind, sequence (8 bytes LE), capture time (f64, 8 bytes LE), payload…]`.
    pub fn frame(self, sequence: u64, captured_at: f64, payload: &[u8]) -> Vec<u8> {
        let mut out = Vec::with_capacity(Self::HEADER + payload.len());
        out.push(self as u8);
        out.extend_from_slice(&sequence.to_le_bytes());
        out.extend_from_slice(&captured_at.to_le_bytes());
        out.extend_from_slice(payload);
        out
    }

    /// The kind, sequence and capture time of a binary message, and its payload.
    pub fn parse(message: &[u8]) -> Option<(Self, u64, f64, &[u8])> {
        let kind = Self::from_byte(*message.first()?)?;
        let sequence = u64::from_le_bytes(message.get(1..9)?.try_into().ok()?);
        let captured_at = f64::from_le_bytes(message.get(9..17)?.try_into().ok()?);
        Some((kind, sequence, captured_at, message.get(Self::HEADER..)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_are_tagged_by_type() {
        let m: ClientMessage =
            serde_json::from_str(r#"{"type":"teleop","linear":0.2,"angular":-0.1}"#).unwrap();
        assert_eq!(
            m,
            ClientMessage::Teleop {
                linear: 0.2,
                angular: -0.1
            }
        );
        assert!(serde_json::from_str::<ClientMessage>(r#"{"type":"fly"}"#).is_err());
        assert!(serde_json::from_str::<ClientMessage>(r#"{"type":"estop","engaged":true,"x":1}"#).is_err());
        // Messages without fields refuse unknown ones too.
        assert_eq!(
            serde_json::from_str::<ClientMessage>(r#"{"type":"acquire"}"#).unwrap(),
            ClientMessage::Acquire {}
        );
        for bad in [
            r#"{"type":"acquire","x":1}"#,
            r#"{"type":"release","client":"a"}"#,
        ] {
            assert!(serde_json::from_str::<ClientMessage>(bad).is_err(), "{bad}");
        }
        let e = serde_json::to_string(&ServerMessage::Event {
            level: "info".into(),
            message: "hi".into(),
        })
        .unwrap();
        assert_eq!(e, r#"{"type":"event","level":"info","message":"hi"}"#);
    }

    #[test]
    fn binary_frames_carry_kind_and_sequence() {
        let f = BinaryKind::Costmap.frame(7, 1.5e9, b"png");
        assert_eq!(f[0], 2);
        assert_eq!(u64::from_le_bytes(f[1..9].try_into().unwrap()), 7);
        assert_eq!(&f[17..], b"png");
        assert_eq!(
            BinaryKind::parse(&f),
            Some((BinaryKind::Costmap, 7, 1.5e9, &b"png"[..]))
        );
        assert_eq!(BinaryKind::from_byte(f[0]), Some(BinaryKind::Costmap));
        assert_eq!(BinaryKind::from_byte(9), None);
        assert_eq!(BinaryKind::parse(&f[..12]), None);
    }

    #[test]
    fn settings_patch_refuses_unknown_fields() {
        assert!(serde_json::from_str::<SettingsPatch>(r#"{"max_speed":1}"#).is_err());
        let p: SettingsPatch = serde_json::from_str(r#"{"max_linear":0.3}"#).unwrap();
        assert_eq!(p.max_linear, Some(0.3));
    }
}
