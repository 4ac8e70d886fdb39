//! The ROS 2 messages the robot link speaks, field for field as in their `.msg` files, with CDR codecs.
//!
//! Nested messages (`Time`, `Vector3`, `Pose`, …) are messages too and encode the same way inside
//! their parents: CDR puts no framing around a nested struct, only the alignment of its members.

use serde::Serialize;

use crate::cdr::{CdrError, CdrReader, CdrWriter};

/// A ROS 2 message with its type name and CDR codec.
pub trait RosMessage: Sized {
    /// The ROS 2 type name, e.g. `geometry_msgs/msg/Twist`.
    const TYPE_NAME: &'static str;

    /// Appends the message's fields to a CDR body.
    fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError>;

    /// Reads the message's fields from a CDR body.
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError>;

    /// The whole payload: encapsulation header and body.
    fn to_cdr(&self) -> Result<Vec<u8>, CdrError> {
        let mut w = CdrWriter::new();
        self.write(&mut w)?;
        Ok(w.finish())
    }

    /// Decodes a whole payload. Bytes after the message are ignored (writers may pad the payload).
    fn from_cdr(payload: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(payload)?;
        Self::read(&mut r)
    }
}

/// Serialises fixed-size arrays longer than serde's built-in 32 as plain sequences.
fn as_sequence<S: serde::Serializer>(values: &[f64], s: S) -> Result<S::Ok, S::Error> {
    s.collect_seq(values)
}

/// `builtin_interfaces/msg/Time`: seconds and nanoseconds since the epoch of the clock in use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// The time `seconds` after the epoch, rounded down to a nanosecond.
    pub fn from_seconds(seconds: f64) -> Self {
        let sec = seconds.floor();
        let nanosec = ((seconds - sec) * 1e9).floor().clamp(0.0, 999_999_999.0);
        Self {
            sec: sec.clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32,
            nanosec: nanosec as u32,
        }
    }

    /// Now on the wall clock, as ROS 2 stamps messages.
    pub fn now() -> Self {
        Self::from_nanoseconds(crate::wall_clock_ns())
    }

    pub fn from_nanoseconds(ns: i64) -> Self {
        Self {
            sec: ns
                .div_euclid(1_000_000_000)
                .clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32,
            nanosec: ns.rem_euclid(1_000_000_000) as u32,
        }
    }

    pub fn as_nanoseconds(&self) -> i64 {
        i64::from(self.sec) * 1_000_000_000 + i64::from(self.nanosec)
    }

    pub fn as_seconds(&self) -> f64 {
        f64::from(self.sec) + f64::from(self.nanosec) * 1e-9
    }
}

impl RosMessage for Time {
    const TYPE_NAME: &'static str = "builtin_interfaces/msg/Time";
    fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError> {
        w.write_i32(self.sec);
        w.write_u32(self.nanosec);
        Ok(())
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            sec: r.read_i32()?,
            nanosec: r.read_u32()?,
        })
    }
}

/// `std_msgs/msg/Header`: acquisition time and coordinate frame.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

impl RosMessage for Header {
    const TYPE_NAME: &'static str = "std_msgs/msg/Header";
    fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError> {
        self.stamp.write(w)?;
        w.write_string(&self.frame_id)
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            stamp: Time::read(r)?,
            frame_id: r.read_string()?,
        })
    }
}

/// `geometry_msgs/msg/Vector3`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl RosMessage for Vector3 {
    const TYPE_NAME: &'static str = "geometry_msgs/msg/Vector3";
    fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError> {
        w.write_f64_array(&[self.x, self.y, self.z]);
        Ok(())
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        let [x, y, z] = r.read_f64_array()?;
        Ok(Self { x, y, z })
    }
}

/// `geometry_msgs/msg/Point`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct Point {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl RosMessage for Point {
    const TYPE_NAME: &'static str = "geometry_msgs/msg/Point";
    fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError> {
        w.write_f64_array(&[self.x, self.y, self.z]);
        Ok(())
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        let [x, y, z] = r.read_f64_array()?;
        Ok(Self { x, y, z })
    }
}

/// `geometry_msgs/msg/Quaternion` (x, y, z, w).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Default for Quaternion {
    /// The identity rotation, as the message's default value.
    fn default() -> Self {
        Self {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }
    }
}

impl Quaternion {
    /// A rotation by `yaw` radians about +z (counter-clockwise seen from above, REP 103).
    pub fn from_yaw(yaw: f64) -> Self {
        let (s, c) = (0.5 * yaw).sin_cos();
        Self {
            x: 0.0,
            y: 0.0,
            z: s,
            w: c,
        }
    }

    /// The rotation's heading about +z, in (-π, π].
    pub fn yaw(&self) -> f64 {
        let siny = 2.0 * (self.w * self.z + self.x * self.y);
        let cosy = 1.0 - 2.0 * (self.y * self.y + self.z * self.z);
        siny.atan2(cosy)
    }
}

impl RosMessage for Quaternion {
    const TYPE_NAME: &'static str = "geometry_msgs/msg/Quaternion";
    fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError> {
        w.write_f64_array(&[self.x, self.y, self.z, self.w]);
        Ok(())
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        let [x, y, z, w] = r.read_f64_array()?;
        Ok(Self { x, y, z, w })
    }
}

/// `geometry_msgs/msg/Pose`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct Pose {
    pub position: Point,
    pub orientation: Quaternion,
}

impl RosMessage for Pose {
    const TYPE_NAME: &'static str = "geometry_msgs/msg/Pose";
    fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError> {
        self.position.write(w)?;
        self.orientation.write(w)
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            position: Point::read(r)?,
            orientation: Quaternion::read(r)?,
        })
    }
}

/// Defines a `geometry_msgs` `…WithCovariance` message: a value, then the row-major 6×6 covariance
/// of its six components, as on the wire. The pairs share this one definition (struct, default and
/// codec); a macro rather than a generic struct because each keeps its `.msg` field name (`pose`,
/// `twist`).
macro_rules! with_covariance {
    ($(#[$doc:meta])* $name:ident { $field:ident: $value:ty } = $type_name:literal) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Serialize)]
        pub struct $name {
            pub $field: $value,
            #[serde(serialize_with = "as_sequence")]
            pub covariance: [f64; 36],
        }

        impl Default for $name {
            fn default() -> Self {
                Self {
                    $field: <$value>::default(),
                    covariance: [0.0; 36],
                }
            }
        }

        impl RosMessage for $name {
            const TYPE_NAME: &'static str = $type_name;
            fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError> {
                self.$field.write(w)?;
                w.write_f64_array(&self.covariance);
                Ok(())
            }
            fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
                Ok(Self {
                    $field: <$value>::read(r)?,
                    covariance: r.read_f64_array()?,
                })
            }
        }
    };
}

with_covariance! {
    /// `geometry_msgs/msg/PoseWithCovariance`: row-major 6×6 covariance over (x, y, z, roll, pitch, yaw).
    PoseWithCovariance { pose: Pose } = "geometry_msgs/msg/PoseWithCovariance"
}

/// `geometry_msgs/msg/Twist`: linear (m/s) and angular (rad/s) velocity.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct Twist {
    pub linear: Vector3,
    pub angular: Vector3,
}

impl Twist {
    /// A ground robot's command: forward speed and turn rate (positive = left, REP 103).
    pub fn planar(linear: f64, angular: f64) -> Self {
        Self {
            linear: Vector3 {
                x: linear,
                ..Vector3::default()
            },
            angular: Vector3 {
                z: angular,
                ..Vector3::default()
            },
        }
    }
}

impl RosMessage for Twist {
    const TYPE_NAME: &'static str = "geometry_msgs/msg/Twist";
    fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError> {
        self.linear.write(w)?;
        self.angular.write(w)
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            linear: Vector3::read(r)?,
            angular: Vector3::read(r)?,
        })
    }
}

/// `geometry_msgs/msg/TwistStamped` (Nav2 sends these on `cmd_vel` when `enable_stamped_cmd_vel` is set).
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct TwistStamped {
    pub header: Header,
    pub twist: Twist,
}

impl RosMessage for TwistStamped {
    const TYPE_NAME: &'static str = "geometry_msgs/msg/TwistStamped";
    fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError> {
        self.header.write(w)?;
        self.twist.write(w)
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            header: Header::read(r)?,
            twist: Twist::read(r)?,
        })
    }
}

/// A `Twist` payload is exactly this long (header and six doubles); a `TwistStamped` is always
/// longer (its header alone adds at least 16 bytes), so the length tells the two apart.
pub const TWIST_PAYLOAD_LEN: usize = 52;

/// Decodes a velocity command sent as either `Twist` or `TwistStamped`.
pub fn decode_velocity_command(payload: &[u8]) -> Result<Twist, CdrError> {
    if payload.len() == TWIST_PAYLOAD_LEN {
        Twist::from_cdr(payload)
    } else {
        TwistStamped::from_cdr(payload).map(|t| t.twist)
    }
}

with_covariance! {
    /// `geometry_msgs/msg/TwistWithCovariance`: row-major 6×6 covariance over (x, y, z, rotation about
    /// x, y, z) of the velocity.
    TwistWithCovariance { twist: Twist } = "geometry_msgs/msg/TwistWithCovariance"
}

/// `nav_msgs/msg/Odometry`: pose in `header.frame_id`, twist in `child_frame_id`.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct Odometry {
    pub header: Header,
    pub child_frame_id: String,
    pub pose: PoseWithCovariance,
    pub twist: TwistWithCovariance,
}

impl RosMessage for Odometry {
    const TYPE_NAME: &'static str = "nav_msgs/msg/Odometry";
    fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError> {
        self.header.write(w)?;
        w.write_string(&self.child_frame_id)?;
        self.pose.write(w)?;
        self.twist.write(w)
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            header: Header::read(r)?,
            child_frame_id: r.read_string()?,
            pose: PoseWithCovariance::read(r)?,
            twist: TwistWithCovariance::read(r)?,
        })
    }
}

/// `sensor_msgs/msg/Image`: uncompressed pixels, `step` bytes per row.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    /// Pixel layout, e.g. `rgb8`, `bgr8`, `mono8` (sensor_msgs/image_encodings.hpp).
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    pub data: Vec<u8>,
}

impl Image {
    /// The image's rows of `width × bytes_per_pixel` bytes each (padding past them dropped), or
    /// why `step` and the data cannot hold them (`what` names the image in the reason).
    pub fn rows(&self, bytes_per_pixel: usize, what: &str) -> Result<impl Iterator<Item = &[u8]>, String> {
        let (w, h) = (self.width as usize, self.height as usize);
        let row = w
            .checked_mul(bytes_per_pixel)
            .ok_or_else(|| format!("{w} × {bytes_per_pixel} bytes per row overflows"))?;
        let step = self.step as usize;
        let needed = step.saturating_mul(h);
        if step < row || self.data.len() < needed {
            return Err(format!(
                "{}×{} {} {what} needs step >= {row} and {needed} bytes; has step {step} and {} bytes",
                self.width,
                self.height,
                self.encoding,
                self.data.len()
            ));
        }
        Ok((0..h).map(move |y| &self.data[y * step..y * step + row]))
    }
}

impl RosMessage for Image {
    const TYPE_NAME: &'static str = "sensor_msgs/msg/Image";
    fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError> {
        self.header.write(w)?;
        w.write_u32(self.height);
        w.write_u32(self.width);
        w.write_string(&self.encoding)?;
        w.write_u8(self.is_bigendian);
        w.write_u32(self.step);
        w.write_byte_sequence(&self.data)
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            header: Header::read(r)?,
            height: r.read_u32()?,
            width: r.read_u32()?,
            encoding: r.read_string()?,
            is_bigendian: r.read_u8()?,
            step: r.read_u32()?,
            data: r.read_byte_sequence()?,
        })
    }
}

/// `sensor_msgs/msg/CompressedImage`: a JPEG or PNG file in `data`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize)]
pub struct CompressedImage {
    pub header: Header,
    /// image_transport's convention, e.g. `rgb8; jpeg compressed bgr8`.
    pub format: String,
    pub data: Vec<u8>,
}

impl RosMessage for CompressedImage {
    const TYPE_NAME: &'static str = "sensor_msgs/msg/CompressedImage";
    fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError> {
        self.header.write(w)?;
        w.write_string(&self.format)?;
        w.write_byte_sequence(&self.data)
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            header: Header::read(r)?,
            format: r.read_string()?,
            data: r.read_byte_sequence()?,
        })
    }
}

/// `sensor_msgs/msg/RegionOfInterest`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct RegionOfInterest {
    pub x_offset: u32,
    pub y_offset: u32,
    pub height: u32,
    pub width: u32,
    pub do_rectify: bool,
}

impl RosMessage for RegionOfInterest {
    const TYPE_NAME: &'static str = "sensor_msgs/msg/RegionOfInterest";
    fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError> {
        w.write_u32(self.x_offset);
        w.write_u32(self.y_offset);
        w.write_u32(self.height);
        w.write_u32(self.width);
        w.write_bool(self.do_rectify);
        Ok(())
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            x_offset: r.read_u32()?,
            y_offset: r.read_u32()?,
            height: r.read_u32()?,
            width: r.read_u32()?,
            do_rectify: r.read_bool()?,
        })
    }
}

/// `sensor_msgs/msg/CameraInfo`: calibration of the camera that took the matching images.
///
/// `k` is the row-major 3×3 intrinsic matrix with pixel centres at integer coordinates (ROS's
/// convention), `p` the 3×4 projection matrix, `d` the distortion coefficients of `distortion_model`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CameraInfo {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
    pub r: [f64; 9],
    pub p: [f64; 12],
    pub binning_x: u32,
    pub binning_y: u32,
    pub roi: RegionOfInterest,
}

impl Default for CameraInfo {
    fn default() -> Self {
        Self {
            header: Header::default(),
            height: 0,
            width: 0,
            distortion_model: String::new(),
            d: Vec::new(),
            k: [0.0; 9],
            r: [0.0; 9],
            p: [0.0; 12],
            binning_x: 0,
            binning_y: 0,
            roi: RegionOfInterest::default(),
        }
    }
}

impl CameraInfo {
    /// An ideal pinhole camera (no distortion, square pixels) of the given size.
    pub fn pinhole(header: Header, width: u32, height: u32, focal: f64, cx: f64, cy: f64) -> Self {
        Self {
            header,
            height,
            width,
            distortion_model: "plumb_bob".to_string(),
            d: vec![0.0; 5],
            k: [focal, 0.0, cx, 0.0, focal, cy, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [focal, 0.0, cx, 0.0, 0.0, focal, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
            binning_x: 0,
            binning_y: 0,
            roi: RegionOfInterest::default(),
        }
    }
}

impl RosMessage for CameraInfo {
    const TYPE_NAME: &'static str = "sensor_msgs/msg/CameraInfo";
    fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError> {
        self.header.write(w)?;
        w.write_u32(self.height);
        w.write_u32(self.width);
        w.write_string(&self.distortion_model)?;
        w.write_f64_sequence(&self.d)?;
        w.write_f64_array(&self.k);
        w.write_f64_array(&self.r);
        w.write_f64_array(&self.p);
        w.write_u32(self.binning_x);
        w.write_u32(self.binning_y);
        self.roi.write(w)
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            header: Header::read(r)?,
            height: r.read_u32()?,
            width: r.read_u32()?,
            distortion_model: r.read_string()?,
            d: r.read_f64_sequence()?,
            k: r.read_f64_array()?,
            r: r.read_f64_array()?,
            p: r.read_f64_array()?,
            binning_x: r.read_u32()?,
            binning_y: r.read_u32()?,
            roi: RegionOfInterest::read(r)?,
        })
    }
}

/// The message types this crate can decode by name.
pub const KNOWN_TYPES: &[&str] = &[
    Time::TYPE_NAME,
    Header::TYPE_NAME,
    Twist::TYPE_NAME,
    TwistStamped::TYPE_NAME,
    Odometry::TYPE_NAME,
    Image::TYPE_NAME,
    CompressedImage::TYPE_NAME,
    CameraInfo::TYPE_NAME,
];

/// A message of any type in [`KNOWN_TYPES`], for tools that handle messages by type name.
/// Serialises as the message itself, fields in `.msg` order.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum AnyMessage {
    Time(Time),
    Header(Header),
    Twist(Twist),
    TwistStamped(TwistStamped),
    // The two large ones are boxed so that the enum stays small.
    Odometry(Box<Odometry>),
    Image(Image),
    CompressedImage(CompressedImage),
    CameraInfo(Box<CameraInfo>),
}

impl AnyMessage {
    /// Decodes a payload of the named type; `None` for a type not in [`KNOWN_TYPES`].
    pub fn decode(type_name: &str, payload: &[u8]) -> Option<Result<Self, CdrError>> {
        Some(match type_name {
            Time::TYPE_NAME => Time::from_cdr(payload).map(Self::Time),
            Header::TYPE_NAME => Header::from_cdr(payload).map(Self::Header),
            Twist::TYPE_NAME => Twist::from_cdr(payload).map(Self::Twist),
            TwistStamped::TYPE_NAME => TwistStamped::from_cdr(payload).map(Self::TwistStamped),
            Odometry::TYPE_NAME => Odometry::from_cdr(payload).map(|m| Self::Odometry(Box::new(m))),
            Image::TYPE_NAME => Image::from_cdr(payload).map(Self::Image),
            CompressedImage::TYPE_NAME => CompressedImage::from_cdr(payload).map(Self::CompressedImage),
            CameraInfo::TYPE_NAME => CameraInfo::from_cdr(payload).map(|m| Self::CameraInfo(Box::new(m))),
            _ => return None,
        })
    }
}

#[cfg(test)]
mod tests;
