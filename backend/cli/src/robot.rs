//! `mast3r-nav sim-robot` and `mast3r-nav robot list|echo|drive`: the robot link from the terminal.
//!
//! `sim-robot` runs the simulator as a robot process on the standard ROS 2 topics. `robot list`,
//! `robot echo` and `robot drive` inspect and drive any robot on the zenoh network, simulated or
//! real, the way `ros2 topic list`, `ros2 topic echo` and `teleop_twist_keyboard` do.

use std::collections::BTreeMap;
use std::io::{BufRead, IsTerminal, Write};
use std::str::FromStr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand, ValueEnum};
use mnav_robot::keys::{self, KeyStyle, MessageType, RobotTopics, TopicName, TypeHashMode};
use mnav_robot::msgs::{AnyMessage, KNOWN_TYPES, RosMessage, TWIST_PAYLOAD_LEN, Twist, TwistStamped};
use mnav_robot::node::{Delivery, RosNode};
use mnav_robot::rmw::{self, GraphEntityKind, Qos};
use mnav_robot::sim_node::{SimRobotNode, SimRobotOptions};
use mnav_sim::SceneSource;
use mnav_sim::realtime::{RealTimeConfig, RealTimeRobot};
use mnav_sim::robot::RobotSpec;
use serde_json::json;
use zenoh::Wait;

use mnav_server::ZenohArgs;

use crate::args::CameraArgs;
use crate::output::print_json_line;

#[derive(Debug, Subcommand)]
pub enum RobotCommand {
    /// The topics and ROS nodes seen on the network (like `ros2 topic list`).
    List(RobotListArgs),
    /// Print a topic's messages (like `ros2 topic echo`).
    Echo(RobotEchoArgs),
    /// Send velocity commands: fixed ones for a while, or from the keyboard.
    Drive(RobotDriveArgs),
}

/// Runs a `robot` command.
pub fn run(command: RobotCommand) -> Result<()> {
    match command {
        RobotCommand::List(a) => list(a),
        RobotCommand::Echo(a) => echo(a),
        RobotCommand::Drive(a) => drive(a),
    }
}

/// A duration on the command line: `2s`, `500ms`, `1.5` (seconds) or `1m`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DurationArg(pub Duration);

impl FromStr for DurationArg {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let s = s.trim();
        let (number, scale) = if let Some(n) = s.strip_suffix("ms") {
            (n, 1e-3)
        } else if let Some(n) = s.strip_suffix('s') {
            (n, 1.0)
        } else if let Some(n) = s.strip_suffix('m') {
            (n, 60.0)
        } else {
            (s, 1.0)
        };
        number
            .trim()
            .parse::<f64>()
            .ok()
            .map(|v| v * scale)
            .filter(|v| v.is_finite() && *v >= 0.0)
            .and_then(|v| Duration::try_from_secs_f64(v).ok())
            .map(DurationArg)
            .ok_or_else(|| format!("{s:?} is not a duration: expected e.g. 2s, 500ms, 1.5 or 1m"))
    }
}

/// The key-expression styles a robot may speak.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum StyleName {
    /// zenoh-bridge-ros2dds: the topic name without its leading '/'.
    Bridge,
    /// rmw_zenoh (Jazzy and later): domain/topic/type/RIHS01 hash, attachments, liveliness tokens.
    Rmw,
    /// rmw_zenoh on Humble: as rmw, with TypeHashNotSupported for the hash.
    RmwHumble,
}

/// Which robot: its namespace and how its topics are keyed.
#[derive(Debug, Args)]
pub struct TopicArgs {
    /// The robot's ROS namespace, e.g. robot1 (default: none).
    #[arg(long, default_value = "")]
    namespace: String,
    /// Key expressions of the robot's topics.
    #[arg(long, value_enum, default_value = "bridge")]
    style: StyleName,
    /// ROS domain id (rmw styles).
    #[arg(long, default_value_t = 0, env = "ROS_DOMAIN_ID")]
    domain: u32,
}

impl TopicArgs {
    fn style(&self) -> KeyStyle {
        match self.style {
            StyleName::Bridge => KeyStyle::Bridge,
            StyleName::Rmw => KeyStyle::Rmw {
                domain: self.domain,
                hashes: TypeHashMode::Rihs01,
            },
            StyleName::RmwHumble => KeyStyle::Rmw {
                domain: self.domain,
                hashes: TypeHashMode::NotSupported,
            },
        }
    }
}

fn style_label(style: KeyStyle) -> String {
    match style {
        KeyStyle::Bridge => "zenoh-bridge-ros2dds keys".to_string(),
        KeyStyle::Rmw {
            domain,
            hashes: TypeHashMode::Rihs01,
        } => format!("rmw_zenoh keys, domain {domain}"),
        KeyStyle::Rmw {
            domain,
            hashes: TypeHashMode::NotSupported,
        } => format!("rmw_zenoh (Humble) keys, domain {domain}"),
    }
}

#[derive(Debug, Args)]
pub struct SimRobotArgs {
    /// Scene: procedural:SEED[:small|medium|large] or mesh:PATH[?up=z&scale=0.01] (OBJ+MTL, glTF, GLB).
    #[arg(long, default_value = "procedural:0:small")]
    scene: SceneSource,
    /// Camera frames (and simulation steps) per second.
    #[arg(long, default_value_t = 10.0)]
    rate: f32,
    #[command(flatten)]
    camera: CameraArgs,
    /// JPEG quality of camera/image_raw/compressed (1-100).
    #[arg(long, default_value_t = 80, value_parser = clap::value_parser!(u8).range(1..=100))]
    jpeg_quality: u8,
    /// Do not publish camera/image_raw (uncompressed RGB).
    #[arg(long)]
    no_raw: bool,
    /// Do not publish camera/image_raw/compressed (JPEG).
    #[arg(long)]
    no_compressed: bool,
    /// Do not publish camera/depth/image_raw (16UC1 millimetres) and its camera_info: a
    /// colour-only camera.
    #[arg(long)]
    no_depth: bool,
    /// Exit after this long (e.g. 30s); default: run until interrupted.
    #[arg(long = "for", value_name = "DURATION")]
    run_for: Option<DurationArg>,
    #[command(flatten)]
    topics: TopicArgs,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

pub fn sim_robot(args: SimRobotArgs) -> Result<()> {
    if !(args.rate.is_finite() && args.rate > 0.0 && args.rate <= 1000.0) {
        bail!("--rate {} is not a frame rate between 0 and 1000 Hz", args.rate);
    }
    let camera = args.camera.spec()?;
    let scene = args.scene.build()?;
    let spec = RobotSpec::default();
    let start = mnav_sim::route::default_start(&scene, &spec)
        .with_context(|| format!("{}: no free spot to start the robot", scene.name))?;
    let config = RealTimeConfig {
        rate_hz: args.rate,
        ..RealTimeConfig::default()
    };
    let scene_name = scene.name.clone();
    let robot = RealTimeRobot::new(scene, spec, camera, config, start, 0.0);
    let style = args.topics.style();
    let (session, endpoints) = args.zenoh.open()?;
    let options = SimRobotOptions {
        namespace: args.topics.namespace.clone(),
        style,
        jpeg_quality: args.jpeg_quality,
        publish_raw: !args.no_raw,
        publish_depth: !args.no_depth,
        publish_compressed: !args.no_compressed,
        ..SimRobotOptions::default()
    };
    let node = SimRobotNode::spawn(&session, robot, options)?;
    let t = node.topics();
    println!(
        "sim-robot: {scene_name}, {}x{} at {} Hz; cmd_vel {} -> odom {}, {} ({}); zenoh {} {endpoints}",
        camera.width,
        camera.height,
        args.rate,
        t.cmd_vel,
        t.odom,
        t.image_compressed,
        style_label(style),
        session.zid(),
    );
    std::io::stdout().flush()?;
    let started = Instant::now();
    loop {
        std::thread::sleep(Duration::from_millis(100));
        if !node.is_running() {
            break;
        }
        if args.run_for.is_some_and(|d| started.elapsed() >= d.0) {
            break;
        }
    }
    let stats = node.shutdown()?;
    println!(
        "sim-robot: {} frames published ({} skipped), {} commands received ({} rejected)",
        stats.frames, stats.skipped_frames, stats.commands, stats.rejected_commands
    );
    Ok(())
}

#[derive(Debug, Args)]
pub struct RobotListArgs {
    /// How long to watch the network for traffic and ROS graph tokens.
    #[arg(long = "for", default_value = "1s", value_name = "DURATION")]
    watch_for: DurationArg,
    /// Print one JSON line with topics and nodes as the last line.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

/// Samples seen on one key while `robot list` watched.
#[derive(Debug, Default, Clone)]
struct KeyTraffic {
    messages: u64,
    bytes: u64,
    sources: Vec<Option<String>>,
}

/// What `robot list` learnt about one topic.
#[derive(Debug, Default, serde::Serialize)]
struct TopicSummary {
    types: Vec<String>,
    styles: Vec<&'static str>,
    keys: Vec<String>,
    messages: u64,
    bytes: u64,
    rate_hz: f64,
    /// Publishers seen sending (bridge and rmw styles), or declared (rmw liveliness), whichever
    /// is more.
    publishers: usize,
    subscribers: usize,
    #[serde(skip)]
    sources: Vec<Option<String>>,
    #[serde(skip)]
    declared_publishers: usize,
}

fn push_unique<T: PartialEq>(items: &mut Vec<T>, item: T) {
    if !items.contains(&item) {
        items.push(item);
    }
}

pub fn list(args: RobotListArgs) -> Result<()> {
    let (session, _) = args.zenoh.open()?;
    // Traffic: every key that carries samples while we watch, and who sent them (publishers are
    // told apart by their samples' timestamps or rmw GIDs: see mnav_robot::node::sample_source).
    let traffic: Arc<Mutex<BTreeMap<String, KeyTraffic>>> = Arc::default();
    let t = traffic.clone();
    let _subscriber = session
        .declare_subscriber("**")
        .callback(move |sample| {
            let attachment = sample
                .attachment()
                .map(|a| mnav_robot::rmw::Attachment::decode(&a.to_bytes()));
            let source = mnav_robot::node::sample_source(&sample, attachment.as_ref());
            let mut t = t.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            let entry = t.entry(sample.key_expr().as_str().to_string()).or_default();
            entry.messages += 1;
            entry.bytes += sample.payload().len() as u64;
            push_unique(&mut entry.sources, source);
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribing to **: {e}"))?;
    std::thread::sleep(args.watch_for.0);
    let seconds = args.watch_for.0.as_secs_f64().max(1e-3);
    let traffic = traffic
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .clone();
    // The ROS graph: rmw_zenoh liveliness tokens of every domain (asked last, once the session
    // has surely met its peers).
    let replies = session
        .liveliness()
        .get("@ros2_lv/**")
        .timeout(
            args.watch_for
                .0
                .clamp(Duration::from_millis(200), Duration::from_secs(2)),
        )
        .wait()
        .map_err(|e| anyhow::anyhow!("querying liveliness tokens: {e}"))?;
    let mut entities = Vec::new();
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result()
            && let Some(entity) = rmw::parse_token(sample.key_expr().as_str())
        {
            entities.push(entity);
        }
    }

    let mut topics: BTreeMap<String, TopicSummary> = BTreeMap::new();
    for (
        key,
        KeyTraffic {
            messages,
            bytes,
            sources,
        },
    ) in traffic
    {
        let (topic, ty, style) = match keys::parse_rmw_key(&key) {
            Some(k) => (k.topic, Some(k.ros_type), "rmw"),
            None => (
                format!("/{key}"),
                keys::type_for_topic_name(&key).map(str::to_string),
                "bridge",
            ),
        };
        let summary = topics.entry(topic).or_default();
        if let Some(ty) = ty {
            push_unique(&mut summary.types, ty);
        }
        push_unique(&mut summary.styles, style);
        summary.keys.push(key);
        summary.messages += messages;
        summary.bytes += bytes;
        summary.rate_hz = summary.messages as f64 / seconds;
        for source in sources {
            push_unique(&mut summary.sources, source);
        }
    }
    for summary in topics.values_mut() {
        // Samples that name no publisher count as one.
        summary.publishers = summary.sources.len();
    }
    let mut nodes = Vec::new();
    for e in &entities {
        match (&e.topic, e.kind) {
            (None, GraphEntityKind::Node) => push_unique(&mut nodes, e.node.clone()),
            (Some(topic), kind) => {
                let summary = topics.entry(topic.clone()).or_default();
                if let Some(ty) = &e.ros_type {
                    push_unique(&mut summary.types, ty.clone());
                }
                push_unique(&mut summary.styles, "rmw");
                match kind {
                    GraphEntityKind::Publisher => summary.declared_publishers += 1,
                    GraphEntityKind::Subscription => summary.subscribers += 1,
                    _ => {}
                }
            }
            (None, _) => {}
        }
    }
    for summary in topics.values_mut() {
        summary.publishers = summary.publishers.max(summary.declared_publishers);
    }
    nodes.sort();
    if args.json {
        return print_json_line(&json!({"topics": topics, "nodes": nodes}));
    }
    if topics.is_empty() && nodes.is_empty() {
        println!(
            "nothing seen in {:.1} s (is a robot running, on the same zenoh endpoints?)",
            seconds
        );
        return Ok(());
    }
    let width = topics.keys().map(String::len).max().unwrap_or(0);
    for (topic, s) in &topics {
        let ty = if s.types.is_empty() {
            "?".to_string()
        } else {
            s.types.join(", ")
        };
        let graph = if s.publishers + s.subscribers > 0 {
            let warning = if s.publishers > 1 {
                " (more than one publisher!)"
            } else {
                ""
            };
            format!(", {} pub / {} sub{warning}", s.publishers, s.subscribers)
        } else {
            String::new()
        };
        let size = if s.messages > 0 {
            format!(", {:.0} B each", s.bytes as f64 / s.messages as f64)
        } else {
            String::new()
        };
        println!(
            "{topic:width$}  {ty}  [{}] {:.1} Hz{size}{graph}",
            s.styles.join("+"),
            s.rate_hz
        );
    }
    for node in &nodes {
        println!("node {node}");
    }
    Ok(())
}

#[derive(Debug, Args)]
pub struct RobotEchoArgs {
    /// Topic, e.g. /odom or camera/camera_info (relative names are under --namespace).
    topic: String,
    /// Message type, e.g. nav_msgs/msg/Odometry. Default: from the rmw key, or guessed from the
    /// topic name (cmd_vel, odom, image_raw, compressed, camera_info).
    #[arg(long = "type", value_name = "TYPE")]
    message_type: Option<String>,
    /// Exit after this many messages.
    #[arg(long)]
    count: Option<u64>,
    /// Exit after this long (e.g. 5s); an error if no message arrived by then.
    #[arg(long = "for", value_name = "DURATION")]
    run_for: Option<DurationArg>,
    /// Print each message as one JSON line (arrays in full).
    #[arg(long)]
    json: bool,
    /// Print long arrays (pixels, covariances) in full.
    #[arg(long)]
    full: bool,
    #[command(flatten)]
    topics: TopicArgs,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

pub fn echo(args: RobotEchoArgs) -> Result<()> {
    let topic = TopicName::new(&args.topics.namespace, &args.topic)?;
    if let Some(ty) = &args.message_type
        && !KNOWN_TYPES.contains(&ty.as_str())
    {
        bail!("unknown message type {ty:?}; known: {}", KNOWN_TYPES.join(", "));
    }
    let style = args.topics.style();
    let key = match (style, &args.message_type) {
        (KeyStyle::Bridge, _) => topic.relative().to_string(),
        (KeyStyle::Rmw { domain, .. }, Some(ty)) => {
            format!("{domain}/{}/{}/*", topic.relative(), keys::ros_to_dds_type(ty))
        }
        (KeyStyle::Rmw { domain, .. }, None) => format!("{domain}/{}/*/*", topic.relative()),
    };
    let fixed_type = args
        .message_type
        .clone()
        .or_else(|| keys::type_for_topic_name(topic.as_str()).map(str::to_string));
    if style == KeyStyle::Bridge && fixed_type.is_none() {
        bail!("{topic}: cannot tell the message type from the name; give --type");
    }
    let (session, _) = args.zenoh.open()?;
    let subscriber = session
        .declare_subscriber(key.clone())
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribing to {key}: {e}"))?;
    let started = Instant::now();
    let mut printed = 0u64;
    let stdout = std::io::stdout();
    while args.count.is_none_or(|n| printed < n) {
        let sample = match args.run_for {
            Some(d) => {
                let left = d.0.saturating_sub(started.elapsed());
                match subscriber.recv_timeout(left) {
                    Ok(Some(sample)) => sample,
                    _ => break,
                }
            }
            None => subscriber
                .recv()
                .map_err(|e| anyhow::anyhow!("receiving on {key}: {e}"))?,
        };
        let sample_key = sample.key_expr().as_str();
        let payload = sample.payload().to_bytes();
        let ty = match (keys::parse_rmw_key(sample_key), &args.message_type) {
            (Some(k), _) => k.ros_type,
            (None, Some(given)) => given.clone(),
            // A bridge cmd_vel may carry either kind of command; the length tells which.
            (None, None)
                if fixed_type.as_deref() == Some(Twist::TYPE_NAME) && payload.len() != TWIST_PAYLOAD_LEN =>
            {
                TwistStamped::TYPE_NAME.to_string()
            }
            (None, None) => fixed_type.clone().unwrap_or_default(),
        };
        let message = match AnyMessage::decode(&ty, &payload) {
            Some(Ok(message)) => message,
            Some(Err(e)) => {
                eprintln!("{sample_key}: not a valid {ty}: {e}");
                continue;
            }
            None => {
                eprintln!(
                    "{sample_key}: cannot decode {ty:?} (known: {})",
                    KNOWN_TYPES.join(", ")
                );
                continue;
            }
        };
        // JSON text keeps the fields in message order (a serde_json::Value would sort them).
        let json = serde_json::to_string(&message)?;
        let mut out = stdout.lock();
        if args.json {
            writeln!(out, "{json}")?;
        } else {
            let mut text = String::new();
            write_yaml(&mut text, &serde_json::from_str::<Tree>(&json)?, 0, args.full);
            writeln!(out, "{text}---")?;
        }
        out.flush()?;
        printed += 1;
    }
    if printed == 0 {
        bail!(
            "no message on {key} within {:.1} s",
            started.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

/// Arrays longer than this are summarised unless `--full`.
const SHORT_ARRAY: usize = 16;

/// A parsed JSON document that keeps object fields in their order.
#[derive(Debug, Clone, PartialEq)]
enum Tree {
    Scalar(String),
    Text(String),
    List(Vec<Tree>),
    Fields(Vec<(String, Tree)>),
}

impl<'de> serde::Deserialize<'de> for Tree {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        deserializer.deserialize_any(TreeVisitor)
    }
}

struct TreeVisitor;

impl<'de> serde::de::Visitor<'de> for TreeVisitor {
    type Value = Tree;

    fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("a JSON value")
    }
    fn visit_bool<E>(self, v: bool) -> Result<Tree, E> {
        Ok(Tree::Scalar(v.to_string()))
    }
    fn visit_i64<E>(self, v: i64) -> Result<Tree, E> {
        Ok(Tree::Scalar(v.to_string()))
    }
    fn visit_u64<E>(self, v: u64) -> Result<Tree, E> {
        Ok(Tree::Scalar(v.to_string()))
    }
    fn visit_f64<E>(self, v: f64) -> Result<Tree, E> {
        // Debug keeps the decimal point of whole numbers (1.0, not 1), as ROS prints doubles.
        Ok(Tree::Scalar(format!("{v:?}")))
    }
    fn visit_str<E>(self, v: &str) -> Result<Tree, E> {
        Ok(Tree::Text(v.to_string()))
    }
    fn visit_unit<E>(self) -> Result<Tree, E> {
        Ok(Tree::Scalar("null".to_string()))
    }
    fn visit_seq<A: serde::de::SeqAccess<'de>>(self, mut seq: A) -> Result<Tree, A::Error> {
        let mut items = Vec::new();
        while let Some(item) = seq.next_element()? {
            items.push(item);
        }
        Ok(Tree::List(items))
    }
    fn visit_map<A: serde::de::MapAccess<'de>>(self, mut map: A) -> Result<Tree, A::Error> {
        let mut fields = Vec::new();
        while let Some(entry) = map.next_entry::<String, Tree>()? {
            fields.push(entry);
        }
        Ok(Tree::Fields(fields))
    }
}

/// A YAML-like rendering, as `ros2 topic echo` prints messages.
fn write_yaml(out: &mut String, tree: &Tree, indent: usize, full: bool) {
    let pad = "  ".repeat(indent);
    let Tree::Fields(fields) = tree else { return };
    for (name, value) in fields {
        match value {
            Tree::Fields(_) => {
                out.push_str(&format!("{pad}{name}:\n"));
                write_yaml(out, value, indent + 1, full);
            }
            Tree::List(items) if items.len() > SHORT_ARRAY && !full => {
                out.push_str(&format!("{pad}{name}: '<{} values>'\n", items.len()));
            }
            Tree::List(items) => {
                let items: Vec<String> = items
                    .iter()
                    .map(|item| match item {
                        Tree::Scalar(s) => s.clone(),
                        Tree::Text(s) => format!("{s:?}"),
                        _ => "{...}".to_string(),
                    })
                    .collect();
                out.push_str(&format!("{pad}{name}: [{}]\n", items.join(", ")));
            }
            Tree::Text(s) if s.is_empty() => out.push_str(&format!("{pad}{name}: ''\n")),
            Tree::Text(s) | Tree::Scalar(s) => out.push_str(&format!("{pad}{name}: {s}\n")),
        }
    }
}

#[derive(Debug, Args)]
pub struct RobotDriveArgs {
    /// Forward speed (m/s). With --angular and --for: drive without the keyboard.
    #[arg(long, allow_hyphen_values = true)]
    linear: Option<f64>,
    /// Turn rate (rad/s, positive = left).
    #[arg(long, allow_hyphen_values = true)]
    angular: Option<f64>,
    /// How long to drive (e.g. 2s); default with --linear/--angular: until interrupted.
    #[arg(long = "for", value_name = "DURATION")]
    run_for: Option<DurationArg>,
    /// Commands per second (robots stop when commands stop: 250 ms for the simulator).
    #[arg(long, default_value_t = 20.0)]
    rate: f64,
    /// Send geometry_msgs/msg/TwistStamped (Nav2's stamped cmd_vel) instead of Twist.
    #[arg(long)]
    stamped: bool,
    /// Do not send a zero velocity when done.
    #[arg(long)]
    no_stop: bool,
    /// How long to wait for the robot's cmd_vel subscription before driving anyway.
    #[arg(long, default_value = "5s", value_name = "DURATION")]
    wait: DurationArg,
    /// Keyboard mode: starting forward speed (m/s).
    #[arg(long, default_value_t = 0.3)]
    speed: f64,
    /// Keyboard mode: starting turn rate (rad/s).
    #[arg(long, default_value_t = 0.8)]
    turn: f64,
    #[command(flatten)]
    topics: TopicArgs,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

/// Sends velocity commands on one robot's `cmd_vel`.
struct Driver {
    publisher: mnav_robot::node::TopicPublisher,
    stamped: bool,
    sent: u64,
    // Keeps the node's liveliness token (rmw styles) as long as the publisher.
    _node: RosNode,
}

impl Driver {
    fn send(&mut self, linear: f64, angular: f64) -> Result<()> {
        let twist = Twist::planar(linear, angular);
        if self.stamped {
            self.publisher.put(&TwistStamped {
                header: mnav_robot::msgs::Header {
                    stamp: mnav_robot::msgs::Time::now(),
                    frame_id: "base_link".to_string(),
                },
                twist,
            })?;
        } else {
            self.publisher.put(&twist)?;
        }
        self.sent += 1;
        Ok(())
    }

    fn stop(&mut self) -> Result<()> {
        // A few times: the last command of a stream matters most, and best effort may lose one.
        for _ in 0..3 {
            self.send(0.0, 0.0)?;
            std::thread::sleep(Duration::from_millis(10));
        }
        Ok(())
    }
}

pub fn drive(args: RobotDriveArgs) -> Result<()> {
    if !(args.rate.is_finite() && args.rate > 0.0 && args.rate <= 1000.0) {
        bail!("--rate {} is not a command rate between 0 and 1000 Hz", args.rate);
    }
    let fixed = args.linear.is_some() || args.angular.is_some() || args.run_for.is_some();
    if !fixed && !std::io::stdin().is_terminal() {
        bail!("give --linear/--angular (and --for), or run on a terminal for keyboard driving");
    }
    let style = args.topics.style();
    let topics = RobotTopics::new(&args.topics.namespace)?;
    let (session, _) = args.zenoh.open()?;
    let node = RosNode::new(&session, style, &args.topics.namespace, "mast3r_nav_teleop")?;
    let ty = if args.stamped {
        MessageType::of::<TwistStamped>()
    } else {
        MessageType::of::<Twist>()
    };
    let publisher = node.publisher(&topics.cmd_vel, ty, Qos::DEFAULT, Delivery::Urgent)?;
    if !publisher.wait_for_subscribers(args.wait.0)? {
        eprintln!(
            "warning: nothing subscribes to {} yet; sending anyway",
            publisher.key()
        );
    }
    let key = publisher.key().to_string();
    let mut driver = Driver {
        publisher,
        stamped: args.stamped,
        sent: 0,
        _node: node,
    };
    let period = Duration::from_secs_f64(1.0 / args.rate);
    let started = Instant::now();
    if fixed {
        let (linear, angular) = (args.linear.unwrap_or(0.0), args.angular.unwrap_or(0.0));
        let mut next = Instant::now();
        while args.run_for.is_none_or(|d| started.elapsed() < d.0) {
            driver.send(linear, angular)?;
            next += period;
            std::thread::sleep(next.saturating_duration_since(Instant::now()));
        }
    } else {
        keyboard(&mut driver, period, args.speed, args.turn)?;
    }
    if !args.no_stop {
        driver.stop()?;
    }
    println!(
        "sent {} commands on {key} over {:.1} s",
        driver.sent,
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

/// What a key of teleop_twist_keyboard's layout asks for: (forward, turn) as multiples of the
/// current speed and turn rate.
fn teleop_key(key: char) -> Option<(f64, f64)> {
    Some(match key {
        'i' | 'w' => (1.0, 0.0),
        ',' | 's' => (-1.0, 0.0),
        'j' | 'a' => (0.0, 1.0),
        'l' | 'd' => (0.0, -1.0),
        'u' => (1.0, 1.0),
        'o' => (1.0, -1.0),
        'm' => (-1.0, -1.0),
        '.' => (-1.0, 1.0),
        'k' | 'x' | ' ' => (0.0, 0.0),
        _ => return None,
    })
}

/// Keyboard driving on a terminal: type keys and press Enter (the terminal is left in its normal
/// line mode). Commands go out at the command rate the whole time, so the robot keeps the last
/// motion asked for until `k` (stop) or `q` (quit).
fn keyboard(driver: &mut Driver, period: Duration, speed: f64, turn: f64) -> Result<()> {
    println!(
        "keyboard driving, keys then Enter:\n  u i o    forward (left, straight, right)\n  j k l    \
         turn left, stop, turn right\n  m , .    backward\n  w a s d x  also work\n  \
         + / -    speeds x1.1 / x0.9\n  q        quit (the robot stops)"
    );
    let (tx, rx) = std::sync::mpsc::channel::<String>();
    std::thread::spawn(move || {
        for line in std::io::stdin().lock().lines() {
            let Ok(line) = line else { break };
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let (mut speed, mut turn) = (speed, turn);
    let mut motion = (0.0, 0.0);
    loop {
        match rx.recv_timeout(period) {
            Ok(line) => {
                for key in line.chars() {
                    match key {
                        'q' => return Ok(()),
                        '+' => (speed, turn) = (speed * 1.1, turn * 1.1),
                        '-' => (speed, turn) = (speed * 0.9, turn * 0.9),
                        other => {
                            if let Some(m) = teleop_key(other) {
                                motion = m;
                            }
                        }
                    }
                }
                println!(
                    "linear {:+.2} m/s, angular {:+.2} rad/s (speed {speed:.2}, turn {turn:.2})",
                    motion.0 * speed,
                    motion.1 * turn
                );
            }
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
            // Standard input closed: stop driving.
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => return Ok(()),
        }
        driver.send(motion.0 * speed, motion.1 * turn)?;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_parse() {
        let d = |s: &str| s.parse::<DurationArg>().map(|d| d.0);
        assert_eq!(d("2s"), Ok(Duration::from_secs(2)));
        assert_eq!(d("500ms"), Ok(Duration::from_millis(500)));
        assert_eq!(d("1.5"), Ok(Duration::from_millis(1500)));
        assert_eq!(d("1m"), Ok(Duration::from_secs(60)));
        for bad in ["", "s", "-1s", "2h", "abc", "inf"] {
            assert!(d(bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn teleop_keys_follow_teleop_twist_keyboard() {
        assert_eq!(teleop_key('i'), Some((1.0, 0.0)));
        assert_eq!(teleop_key('j'), Some((0.0, 1.0)), "j turns left (positive)");
        assert_eq!(teleop_key('.'), Some((-1.0, 1.0)));
        assert_eq!(teleop_key('k'), Some((0.0, 0.0)));
        assert_eq!(teleop_key('z'), None);
    }

    #[test]
    fn yaml_keeps_message_order_and_summarises_long_arrays() {
        let json = r#"{"header": {"stamp": {"sec": 1, "nanosec": 2}, "frame_id": ""},
                       "format": "jpeg", "data": [0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0], "d": [1.0, 0.5]}"#;
        let tree: Tree = serde_json::from_str(json).unwrap();
        let mut text = String::new();
        write_yaml(&mut text, &tree, 0, false);
        assert_eq!(
            text,
            "header:\n  stamp:\n    sec: 1\n    nanosec: 2\n  frame_id: ''\nformat: jpeg\n\
             data: '<20 values>'\nd: [1.0, 0.5]\n"
        );
        let mut full = String::new();
        write_yaml(&mut full, &tree, 0, true);
        assert!(full.contains("data: [0, 0,"), "{full}");
    }
}
