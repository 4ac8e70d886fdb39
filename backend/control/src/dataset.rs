//! Training samples and their compact byte format.
//!
//! A sample keeps what the encodings need, not the encodings: the WayPixel goal-ness image and the
//! WayObject goal-ness image at the network's 60×80 (one byte per pixel; 255 marks "no object" in
//! the WayObject plane), the ground-truth rollout and the remaining distance: 9,764 bytes.
//!
//! A shard is `MNAVDS01`, the sample count (u32 LE), then the samples back to back (planes, then 41
//! f32 LE: 10 × (x, y, cos, sin) and the distance), then a CRC-32 of everything before it.

use mnav_core::Waypoint;

use crate::encoding::{CHANNELS, EncodedCostmap, INPUT_HW, sinusoid};
use crate::network::WAYPOINTS;

const MAGIC: &[u8; 8] = b"MNAVDS01";
/// Pixels of one plane.
pub const PLANE: usize = INPUT_HW.0 * INPUT_HW.1;
/// WayObject plane value of pixels no object covers.
pub const NO_OBJECT: u8 = 255;
/// Bytes of one sample.
pub const SAMPLE_BYTES: usize = 2 * PLANE + 4 * (4 * WAYPOINTS + 1);

/// Errors reading a shard.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum DatasetError {
    #[error("not a MASt3R-Nav training shard (bad magic)")]
    Magic,
    #[error("the shard is truncated or has trailing bytes: {found} bytes for {count} samples")]
    Length { count: usize, found: usize },
    #[error("the shard's checksum does not match (corrupted)")]
    Checksum,
    #[error("sample {index}: {reason}")]
    Sample { index: usize, reason: String },
}

/// Which costmap the controller reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CostInput {
    /// Dense pixel-level costs (PixelReact).
    WayPixel,
    /// Object-level costs (ObjectReact).
    WayObject,
}

impl CostInput {
    pub fn name(&self) -> &'static str {
        match self {
            Self::WayPixel => "waypixel",
            Self::WayObject => "wayobject",
        }
    }
}

impl std::str::FromStr for CostInput {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "waypixel" => Ok(Self::WayPixel),
            "wayobject" => Ok(Self::WayObject),
            _ => Err(format!(
                "unknown cost input {s:?} (expected waypixel or wayobject)"
            )),
        }
    }
}

/// One training sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// WayPixel goal-ness at 60×80 (0..=100).
    pub waypixel: Vec<u8>,
    /// WayObject goal-ness at 60×80 (0..=100, [`NO_OBJECT`] where no object).
    pub wayobject: Vec<u8>,
    /// Ground-truth rollout (x, y in waypoint-spacing units, cos, sin).
    pub waypoints: [Waypoint; WAYPOINTS],
    /// Remaining geodesic distance (metres).
    pub distance: f32,
}

impl Sample {
    /// The network input for `input`.
    pub fn encode(&self, input: CostInput) -> EncodedCostmap {
        let (height, width) = INPUT_HW;
        let mut data = Vec::with_capacity(PLANE * CHANNELS);
        match input {
            CostInput::WayPixel => {
                for &g in &self.waypixel {
                    data.extend_from_slice(&sinusoid(f32::from(g)));
                }
            }
            CostInput::WayObject => {
                for &g in &self.wayobject {
                    if g == NO_OBJECT {
                        data.extend_from_slice(&[0.0; CHANNELS]);
                    } else {
                        data.extend_from_slice(&sinusoid(f32::from(g)));
                    }
                }
            }
        }
        EncodedCostmap { height, width, data }
    }

    /// The sample of the mirror-image world (left and right swapped): both planes flipped
    /// horizontally, the rollout's sideways offsets and headings negated, the distance kept. The
    /// camera's image is symmetric about its centre column and a mirrored shortest path is the
    /// shortest path of the mirrored house, so this is as valid a sample as the original; training
    /// on both halves the turns the network must learn and removes any left/right bias of the data.
    pub fn mirrored(&self) -> Self {
        let (_, width) = INPUT_HW;
        let flip = |plane: &[u8]| -> Vec<u8> {
            plane
                .chunks_exact(width)
                .flat_map(|row| row.iter().rev().copied())
                .collect()
        };
        Self {
            waypixel: flip(&self.waypixel),
            wayobject: flip(&self.wayobject),
            waypoints: self.waypoints.map(Waypoint::mirrored),
            distance: self.distance,
        }
    }

    fn write(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.waypixel);
        out.extend_from_slice(&self.wayobject);
        for v in self
            .waypoints
            .iter()
            .flat_map(|w| w.to_array())
            .chain(std::iter::once(self.distance))
        {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }

    fn read(bytes: &[u8], index: usize) -> Result<Self, DatasetError> {
        let bad = |reason: String| DatasetError::Sample { index, reason };
        let waypixel = bytes[..PLANE].to_vec();
        let wayobject = bytes[PLANE..2 * PLANE].to_vec();
        if let Some(v) = waypixel.iter().find(|&&v| v > 100) {
            return Err(bad(format!("WayPixel goal-ness {v} above 100")));
        }
        if let Some(v) = wayobject.iter().find(|&&v| v > 100 && v != NO_OBJECT) {
            return Err(bad(format!("WayObject goal-ness {v} above 100")));
        }
        let floats: Vec<f32> = bytes[2 * PLANE..]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        if let Some(v) = floats.iter().find(|v| !v.is_finite()) {
            return Err(bad(format!("non-finite label {v}")));
        }
        let mut waypoints = [Waypoint::default(); WAYPOINTS];
        for (w, c) in waypoints.iter_mut().zip(floats.chunks_exact(4)) {
            *w = Waypoint::new(c[0], c[1], c[2], c[3]);
        }
        Ok(Self {
            waypixel,
            wayobject,
            waypoints,
            distance: floats[4 * WAYPOINTS],
        })
    }
}

/// The bytes of a shard holding `samples`.
pub fn encode_shard(samples: &[Sample]) -> Vec<u8> {
    let mut out = Vec::with_capacity(16 + samples.len() * SAMPLE_BYTES);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&(samples.len() as u32).to_le_bytes());
    for s in samples {
        s.write(&mut out);
    }
    let crc = crc32fast::hash(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    out
}

/// Reads a shard, validating its length, checksum and values.
pub fn decode_shard(bytes: &[u8]) -> Result<Vec<Sample>, DatasetError> {
    if bytes.len() < 16 || &bytes[..8] != MAGIC {
        return Err(DatasetError::Magic);
    }
    let count = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize;
    let expected = count.checked_mul(SAMPLE_BYTES).and_then(|n| n.checked_add(16));
    if expected != Some(bytes.len()) {
        return Err(DatasetError::Length {
            count,
            found: bytes.len(),
        });
    }
    let (body, crc) = bytes.split_at(bytes.len() - 4);
    if crc32fast::hash(body).to_le_bytes() != crc {
        return Err(DatasetError::Checksum);
    }
    body[12..]
        .chunks_exact(SAMPLE_BYTES)
        .enumerate()
        .map(|(i, c)| Sample::read(c, i))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn sample(seed: u8) -> Sample {
        Sample {
            waypixel: (0..PLANE).map(|i| ((i + seed as usize) % 101) as u8).collect(),
            wayobject: (0..PLANE)
                .map(|i| if i % 7 == 0 { NO_OBJECT } else { (i % 50) as u8 })
                .collect(),
            waypoints: std::array::from_fn(|i| Waypoint::new(i as f32, -(i as f32) * 0.5, 1.0, 0.0)),
            distance: 4.25 + f32::from(seed),
        }
    }

    #[test]
    fn mirroring_flips_the_planes_and_the_sideways_labels() {
        let s = sample(3);
        let m = s.mirrored();
        let (h, w) = INPUT_HW;
        for y in [0, h / 2, h - 1] {
            for x in [0, 1, w / 2, w - 1] {
                assert_eq!(m.waypixel[y * w + x], s.waypixel[y * w + (w - 1 - x)]);
                assert_eq!(m.wayobject[y * w + x], s.wayobject[y * w + (w - 1 - x)]);
            }
        }
        for (a, b) in m.waypoints.iter().zip(&s.waypoints) {
            assert_eq!(a.to_array(), [b.x, -b.y, b.cos, -b.sin]);
        }
        assert_eq!(m.distance, s.distance);
        assert_eq!(m.mirrored(), s, "mirroring twice is the identity");
        // The encoding of the mirror is the mirror of the encoding (channels stay together).
        let (e, em) = (s.encode(CostInput::WayPixel), m.encode(CostInput::WayPixel));
        let px = |enc: &EncodedCostmap, y: usize, x: usize| {
            enc.data[(y * w + x) * CHANNELS..][..CHANNELS].to_vec()
        };
        assert_eq!(px(&em, 7, 2), px(&e, 7, w - 3));
    }

    #[test]
    fn round_trip_and_size() {
        let samples = vec![sample(0), sample(3)];
        let bytes = encode_shard(&samples);
        assert_eq!(bytes.len(), 16 + 2 * SAMPLE_BYTES);
        assert_eq!(SAMPLE_BYTES, 9764);
        assert_eq!(decode_shard(&bytes).unwrap(), samples);
        assert_eq!(decode_shard(&encode_shard(&[])).unwrap(), vec![]);
    }

    #[test]
    fn damage_is_reported() {
        let bytes = encode_shard(&[sample(1)]);
        assert_eq!(
            decode_shard(&bytes[..bytes.len() - 1]),
            Err(DatasetError::Length {
                count: 1,
                found: bytes.len() - 1
            })
        );
        let mut flipped = bytes.clone();
        flipped[100] ^= 1;
        assert_eq!(decode_shard(&flipped), Err(DatasetError::Checksum));
        assert_eq!(decode_shard(b"PNG....."), Err(DatasetError::Magic));
        // A value out of range with a valid checksum is still refused.
        let mut bad = sample(1);
        bad.waypixel[5] = 180;
        assert!(matches!(
            decode_shard(&encode_shard(&[bad])),
            Err(DatasetError::Sample { index: 0, .. })
        ));
    }

    #[test]
    fn wayobject_encoding_zeroes_pixels_without_objects() {
        let s = sample(2);
        let e = s.encode(CostInput::WayObject);
        assert_eq!(&e.data[..CHANNELS], &[0.0; CHANNELS]);
        assert_eq!(&e.data[CHANNELS..2 * CHANNELS], &sinusoid(1.0));
        let p = s.encode(CostInput::WayPixel);
        assert_eq!(&p.data[..CHANNELS], &sinusoid(2.0));
    }

    proptest! {
        #[test]
        fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
            let _ = decode_shard(&bytes);
            let mut framed = MAGIC.to_vec();
            framed.extend_from_slice(&bytes);
            let _ = decode_shard(&framed);
        }
    }
}
