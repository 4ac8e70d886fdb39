//! Topic names and the zenoh key expressions they travel on, in the two styles ROS 2 robots use.
//!
//! - [`KeyStyle::Bridge`] (the default): zenoh-bridge-ros2dds in front of a DDS robot maps a topic to
//!   its name without the leading `/`: `/robot1/cmd_vel` is `robot1/cmd_vel`. Payloads are CDR.
//! - [`KeyStyle::Rmw`]: rmw_zenoh, the zenoh middleware of ROS 2 itself, puts the domain, the type
//!   and its hash in the key: `0/robot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_9c45…`.
//!   Humble's rmw_zenoh writes `TypeHashNotSupported` in place of the hash ([`TypeHashMode`]).
//!   Every sample also carries an attachment and every endpoint a liveliness token ([`crate::rmw`]).
//!
//! Subscriptions in the rmw style match any hash (`*`), so a robot on Humble and one on Jazzy are
//! both heard; publications carry the selected one.

use std::fmt;
use std::str::FromStr;

use crate::type_hash;

/// How rmw_zenoh keys carry the type hash.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TypeHashMode {
    /// REP 2016 `RIHS01_<sha256>` (Iron, Jazzy and later).
    #[default]
    Rihs01,
    /// `TypeHashNotSupported`, as Humble's rmw_zenoh writes.
    NotSupported,
}

/// The placeholder Humble writes in place of a type hash.
pub const TYPE_HASH_NOT_SUPPORTED: &str = "TypeHashNotSupported";

/// Which key expressions a robot's topics travel on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum KeyStyle {
    /// zenoh-bridge-ros2dds: the topic name without its leading `/`.
    #[default]
    Bridge,
    /// rmw_zenoh: `<domain>/<topic>/<dds type>/<type hash>`, with attachments and liveliness tokens.
    Rmw { domain: u32, hashes: TypeHashMode },
}

impl KeyStyle {
    /// The rmw_zenoh style on ROS domain 0 with REP 2016 hashes.
    pub const RMW: KeyStyle = KeyStyle::Rmw {
        domain: 0,
        hashes: TypeHashMode::Rihs01,
    };

    pub fn is_rmw(&self) -> bool {
        matches!(self, KeyStyle::Rmw { .. })
    }
}

/// Why a name is not a usable ROS topic or namespace.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{name:?} is not a valid ROS name: {reason}")]
pub struct NameError {
    pub name: String,
    pub reason: &'static str,
}

/// A fully qualified ROS topic name, e.g. `/robot1/camera/image_raw`.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct TopicName(String);

/// Checks ROS name tokens: `[A-Za-z_][A-Za-z0-9_]*`, separated by single `/`.
fn check_tokens(name: &str, what: &str) -> Result<(), NameError> {
    let error = |reason| NameError {
        name: what.to_string(),
        reason,
    };
    for token in name.split('/') {
        let mut chars = token.chars();
        match chars.next() {
            None => return Err(error("empty token (leading, trailing or doubled '/')")),
            Some(c) if !(c.is_ascii_alphabetic() || c == '_') => {
                return Err(error("a token must start with a letter or '_'"));
            }
            Some(_) => {}
        }
        if !chars.all(|c| c.is_ascii_alphanumeric() || c == '_') {
            return Err(error("only letters, digits, '_' and '/' are allowed"));
        }
    }
    Ok(())
}

impl TopicName {
    /// `relative` under `namespace` (both with or without slashes; an empty namespace is the root).
    /// A `relative` name starting with `/` is absolute and ignores the namespace, as in ROS.
    pub fn new(namespace: &str, relative: &str) -> Result<Self, NameError> {
        let full = if relative.starts_with('/') || namespace.trim_matches('/').is_empty() {
            relative.trim_start_matches('/').to_string()
        } else {
            format!("{}/{}", namespace.trim_matches('/'), relative)
        };
        check_tokens(&full, &full)?;
        Ok(Self(format!("/{full}")))
    }

    /// `/robot1/cmd_vel`.
    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// `robot1/cmd_vel`: the name without its leading `/`.
    pub fn relative(&self) -> &str {
        &self.0[1..]
    }
}

impl fmt::Display for TopicName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl FromStr for TopicName {
    type Err = NameError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        TopicName::new("", s)
    }
}

/// A normalised ROS namespace: `/` or `/robot1`.
pub fn normalise_namespace(namespace: &str) -> Result<String, NameError> {
    let inner = namespace.trim_matches('/');
    if inner.is_empty() {
        return Ok("/".to_string());
    }
    check_tokens(inner, namespace)?;
    Ok(format!("/{inner}"))
}

/// A ROS 2 message type: `package/msg/Name`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct MessageType {
    pub ros_name: &'static str,
}

impl MessageType {
    pub const fn of<M: crate::msgs::RosMessage>() -> Self {
        Self {
            ros_name: M::TYPE_NAME,
        }
    }

    /// The DDS name rmw_zenoh keys use: `geometry_msgs::msg::dds_::Twist_`.
    pub fn dds_name(&self) -> String {
        ros_to_dds_type(self.ros_name)
    }

    /// The hash component of rmw_zenoh keys.
    pub fn hash(&self, mode: TypeHashMode) -> String {
        match mode {
            // Only this crate's own messages are hashed, and every one of them is in the table.
            TypeHashMode::Rihs01 => {
                type_hash::rihs01(self.ros_name).unwrap_or_else(|| TYPE_HASH_NOT_SUPPORTED.to_string())
            }
            TypeHashMode::NotSupported => TYPE_HASH_NOT_SUPPORTED.to_string(),
        }
    }
}

/// `pkg/msg/Name` → `pkg::msg::dds_::Name_`.
pub fn ros_to_dds_type(ros_name: &str) -> String {
    let mut parts: Vec<&str> = ros_name.split('/').collect();
    match parts.pop() {
        Some(name) => {
            let mut out = parts.join("::");
            out.push_str("::dds_::");
            out.push_str(name);
            out.push('_');
            out
        }
        None => ros_name.to_string(),
    }
}

/// `pkg::msg::dds_::Name_` → `pkg/msg/Name`; `None` if the text is not a DDS type name.
pub fn dds_to_ros_type(dds_name: &str) -> Option<String> {
    let (scope, name) = dds_name.split_once("::dds_::")?;
    let name = name.strip_suffix('_')?;
    if scope.is_empty() || name.is_empty() {
        return None;
    }
    Some(format!("{}/{}", scope.replace("::", "/"), name))
}

/// The key a topic's samples are published on.
pub fn publication_key(style: KeyStyle, topic: &TopicName, ty: MessageType) -> String {
    match style {
        KeyStyle::Bridge => topic.relative().to_string(),
        KeyStyle::Rmw { domain, hashes } => format!(
            "{domain}/{}/{}/{}",
            topic.relative(),
            ty.dds_name(),
            ty.hash(hashes)
        ),
    }
}

/// The key expression a topic is subscribed with: in the rmw style any type hash is accepted.
pub fn subscription_key(style: KeyStyle, topic: &TopicName, ty: MessageType) -> String {
    match style {
        KeyStyle::Bridge => topic.relative().to_string(),
        KeyStyle::Rmw { domain, .. } => format!("{domain}/{}/{}/*", topic.relative(), ty.dds_name()),
    }
}

/// An rmw_zenoh data key taken apart.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RmwKey {
    pub domain: u32,
    /// Fully qualified: `/robot1/cmd_vel`.
    pub topic: String,
    /// `geometry_msgs/msg/Twist`.
    pub ros_type: String,
    pub type_hash: String,
}

/// Parses `<domain>/<topic…>/<dds type>/<hash>`; `None` for keys of another shape.
pub fn parse_rmw_key(key: &str) -> Option<RmwKey> {
    let parts: Vec<&str> = key.split('/').collect();
    if parts.len() < 4 {
        return None;
    }
    let domain = parts[0].parse().ok()?;
    let n = parts.len();
    let ros_type = dds_to_ros_type(parts[n - 2])?;
    Some(RmwKey {
        domain,
        topic: format!("/{}", parts[1..n - 2].join("/")),
        ros_type,
        type_hash: parts[n - 1].to_string(),
    })
}

/// The topics of one robot, named as ROS camera drivers and bases name them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RobotTopics {
    /// `geometry_msgs/msg/Twist` (or `TwistStamped`) commands to the base.
    pub cmd_vel: TopicName,
    /// `nav_msgs/msg/Odometry` from the base.
    pub odom: TopicName,
    /// `sensor_msgs/msg/Image`, uncompressed.
    pub image_raw: TopicName,
    /// `sensor_msgs/msg/CompressedImage`, JPEG (image_transport's `compressed` transport).
    pub image_compressed: TopicName,
    /// `sensor_msgs/msg/CameraInfo`.
    pub camera_info: TopicName,
    /// `sensor_msgs/msg/Image`, depth registered to the colour camera (`16UC1` millimetres or
    /// `32FC1` metres), as Gazebo's RGB-D camera and OpenNI-style drivers publish it.
    pub depth_image: TopicName,
    /// `sensor_msgs/msg/CameraInfo` of the depth camera.
    pub depth_camera_info: TopicName,
    /// `sensor_msgs/msg/Image`, depth aligned to the colour image (RealSense's
    /// `align_depth.enable`): its pixels index the colour image's, with the colour intrinsics.
    pub aligned_depth: TopicName,
    /// `nav_msgs/msg/Odometry` in the world frame, stamped like the camera frame it belongs to:
    /// the ground truth a simulator publishes (as Gazebo's ground-truth plugins do).
    pub ground_truth: TopicName,
}

impl RobotTopics {
    /// `cmd_vel`, `odom`, `camera/image_raw`, `camera/image_raw/compressed`, `camera/camera_info`,
    /// `camera/depth/image_raw`, `camera/depth/camera_info` and
    /// `camera/aligned_depth_to_color/image_raw` under `namespace` (`""` or `/` for none).
    pub fn new(namespace: &str) -> Result<Self, NameError> {
        let ns = normalise_namespace(namespace)?;
        Ok(Self {
            cmd_vel: TopicName::new(&ns, "cmd_vel")?,
            odom: TopicName::new(&ns, "odom")?,
            image_raw: TopicName::new(&ns, "camera/image_raw")?,
            image_compressed: TopicName::new(&ns, "camera/image_raw/compressed")?,
            camera_info: TopicName::new(&ns, "camera/camera_info")?,
            depth_image: TopicName::new(&ns, "camera/depth/image_raw")?,
            depth_camera_info: TopicName::new(&ns, "camera/depth/camera_info")?,
            aligned_depth: TopicName::new(&ns, "camera/aligned_depth_to_color/image_raw")?,
            ground_truth: TopicName::new(&ns, "ground_truth/odom")?,
        })
    }
}

/// The message type a well-known topic name suggests (for keys that do not say, as in the bridge
/// style): `…/cmd_vel` is a Twist, `…/odom` an Odometry, and so on.
pub fn type_for_topic_name(topic: &str) -> Option<&'static str> {
    use crate::msgs::{CameraInfo, CompressedImage, Image, Odometry, RosMessage, Twist};
    let last = topic.rsplit('/').next().unwrap_or(topic);
    match last {
        "cmd_vel" | "cmd_vel_nav" | "cmd_vel_teleop" => Some(Twist::TYPE_NAME),
        "odom" | "odometry" => Some(Odometry::TYPE_NAME),
        "compressed" => Some(CompressedImage::TYPE_NAME),
        "camera_info" => Some(CameraInfo::TYPE_NAME),
        "image_raw" | "image" | "image_rect" | "image_color" | "image_rect_color" => Some(Image::TYPE_NAME),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgs::{Odometry, Twist};

    #[test]
    fn bridge_keys_are_topic_names_without_the_slash() {
        let topics = RobotTopics::new("/robot1/").unwrap();
        let twist = MessageType::of::<Twist>();
        assert_eq!(
            publication_key(KeyStyle::Bridge, &topics.cmd_vel, twist),
            "robot1/cmd_vel"
        );
        assert_eq!(
            subscription_key(KeyStyle::Bridge, &topics.image_compressed, twist),
            "robot1/camera/image_raw/compressed"
        );
        let root = RobotTopics::new("").unwrap();
        assert_eq!(root.odom.as_str(), "/odom");
        assert_eq!(publication_key(KeyStyle::default(), &root.odom, twist), "odom");
    }

    #[test]
    fn rmw_keys_carry_domain_type_and_hash() {
        let topics = RobotTopics::new("").unwrap();
        let twist = MessageType::of::<Twist>();
        assert_eq!(
            publication_key(KeyStyle::RMW, &topics.cmd_vel, twist),
            "0/cmd_vel/geometry_msgs::msg::dds_::Twist_/\
             RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
        );
        let humble = KeyStyle::Rmw {
            domain: 7,
            hashes: TypeHashMode::NotSupported,
        };
        let topics = RobotTopics::new("bot").unwrap();
        let odom = MessageType::of::<Odometry>();
        assert_eq!(
            publication_key(humble, &topics.odom, odom),
            "7/bot/odom/nav_msgs::msg::dds_::Odometry_/TypeHashNotSupported"
        );
        assert_eq!(
            subscription_key(humble, &topics.odom, odom),
            "7/bot/odom/nav_msgs::msg::dds_::Odometry_/*"
        );
    }

    #[test]
    fn rmw_keys_parse_back() {
        let key = publication_key(
            KeyStyle::RMW,
            &"/a/camera/image_raw/compressed".parse().unwrap(),
            MessageType::of::<crate::msgs::CompressedImage>(),
        );
        let parsed = parse_rmw_key(&key).unwrap();
        assert_eq!(parsed.domain, 0);
        assert_eq!(parsed.topic, "/a/camera/image_raw/compressed");
        assert_eq!(parsed.ros_type, "sensor_msgs/msg/CompressedImage");
        assert!(parsed.type_hash.starts_with("RIHS01_"));
        assert_eq!(parse_rmw_key("robot1/cmd_vel"), None);
        assert_eq!(parse_rmw_key("x/cmd_vel/a::msg::dds_::B_/h"), None);
        assert_eq!(
            dds_to_ros_type("geometry_msgs::msg::dds_::TwistStamped_").as_deref(),
            Some("geometry_msgs/msg/TwistStamped")
        );
        assert_eq!(dds_to_ros_type("Twist"), None);
    }

    #[test]
    fn names_are_validated() {
        for bad in ["", "/", "a//b", "1abc", "cmd vel", "a/*", "a/**/b", "a$"] {
            assert!(TopicName::new("", bad).is_err(), "{bad:?}");
        }
        assert_eq!(TopicName::new("ns", "/abs").unwrap().as_str(), "/abs");
        assert_eq!(TopicName::new("ns", "rel").unwrap().as_str(), "/ns/rel");
        assert_eq!(normalise_namespace("").unwrap(), "/");
        assert_eq!(normalise_namespace("//r1/").unwrap(), "/r1");
        assert!(normalise_namespace("r 1").is_err());
        assert_eq!(type_for_topic_name("/r/odom"), Some("nav_msgs/msg/Odometry"));
        assert_eq!(type_for_topic_name("cmd_vel"), Some("geometry_msgs/msg/Twist"));
        assert_eq!(type_for_topic_name("/x/unknown"), None);
    }
}
