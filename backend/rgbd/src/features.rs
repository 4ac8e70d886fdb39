//! Sparse features: ORB keypoints and 256-bit descriptors (kornia-imgproc's ORB-SLAM3-style
//! extractor), kept only where the depth image has a reading, since a keypoint without depth cannot
//! be lifted to 3-D and would only make the descriptor matching more ambiguous.

use kornia_imgproc::features::OrbDetector;

use crate::RgbdError;
use crate::image::RgbdImage;

/// One keypoint: image coordinates (pixel centres at integers, like [`crate::Intrinsics`]), the
/// ORB orientation (radians) and the pyramid level it was found on (0: full resolution).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Keypoint {
    pub x: f32,
    pub y: f32,
    pub angle: f32,
    pub octave: u8,
}

/// A 256-bit binary descriptor, compared by Hamming distance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub struct Descriptor(pub [u8; 32]);

impl Descriptor {
    /// The number of differing bits.
    #[inline]
    pub fn hamming(&self, other: &Descriptor) -> u32 {
        hamming_words(&self.words(), &other.words())
    }

    /// The 256 bits as four little-endian 64-bit words, the unit a population count takes.
    #[inline]
    pub fn words(&self) -> [u64; 4] {
        std::array::from_fn(|w| u64::from_le_bytes(std::array::from_fn(|k| self.0[8 * w + k])))
    }
}

/// The Hamming distance of two descriptors given as [`Descriptor::words`].
#[inline]
pub fn hamming_words(a: &[u64; 4], b: &[u64; 4]) -> u32 {
    (a[0] ^ b[0]).count_ones()
        + (a[1] ^ b[1]).count_ones()
        + (a[2] ^ b[2]).count_ones()
        + (a[3] ^ b[3]).count_ones()
}

/// The features of one image: keypoints and their descriptors, index for index. Computed once per
/// image ([`extract`]) and reusable against any number of other images; serialisable so that a
/// map's frames can keep theirs.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "FeaturesData")]
pub struct Features {
    keypoints: Vec<Keypoint>,
    descriptors: Vec<Descriptor>,
}

/// What [`Features`] deserialises through, so that the equal-length invariant is checked.
#[derive(serde::Deserialize)]
struct FeaturesData {
    keypoints: Vec<Keypoint>,
    descriptors: Vec<Descriptor>,
}

impl TryFrom<FeaturesData> for Features {
    type Error = RgbdError;
    fn try_from(data: FeaturesData) -> Result<Self, Self::Error> {
        Features::new(data.keypoints, data.descriptors)
    }
}

impl Features {
    /// Keypoints and descriptors of equal count.
    pub fn new(keypoints: Vec<Keypoint>, descriptors: Vec<Descriptor>) -> Result<Self, RgbdError> {
        if keypoints.len() != descriptors.len() {
            return Err(RgbdError::FeatureCount {
                keypoints: keypoints.len(),
                descriptors: descriptors.len(),
            });
        }
        Ok(Self {
            keypoints,
            descriptors,
        })
    }

    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }

    pub fn keypoints(&self) -> &[Keypoint] {
        &self.keypoints
    }

    pub fn descriptors(&self) -> &[Descriptor] {
        &self.descriptors
    }
}

/// Settings of the ORB extractor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeatureOptions {
    /// Keypoints asked for over all pyramid levels (before those without depth are dropped):
    /// ORB-SLAM's 1000 at 640×480 scaled to a quarter of the pixels, doubled. Asking 1000 gave
    /// the same poses on the simulator's pairs at 1.3× the cost (docs/rgbd-matcher.md).
    pub max_keypoints: usize,
    /// Pyramid levels. ORB-SLAM uses 8 at 640×480; at 320×240 five levels (1.2⁴ ≈ 2× scale)
    /// keep the coarsest level large enough for the 31-px descriptor patch (docs/rgbd-matcher.md).
    pub levels: usize,
    /// Scale between pyramid levels.
    pub scale_factor: f32,
    /// FAST thresholds (0–255 intensity steps): each grid cell tries the first, and falls back to
    /// the second where it finds nothing (ORB-SLAM's 20 / 7).
    pub fast_threshold: u8,
    pub min_fast_threshold: u8,
}

impl Default for FeatureOptions {
    fn default() -> Self {
        Self {
            max_keypoints: 1000,
            levels: 5,
            scale_factor: 1.2,
            fast_threshold: 20,
            min_fast_threshold: 7,
        }
    }
}

/// Smallest side the extractor is run on: below this the descriptor patch (31 px) and the
/// extractor's border leave no room for a keypoint.
const MIN_SIDE: u32 = 48;

/// ORB features of an image, keeping those whose pixel has a valid depth reading.
pub fn extract(image: &RgbdImage, options: &FeatureOptions) -> Result<Features, RgbdError> {
    let size = image.size();
    if size.width < MIN_SIDE || size.height < MIN_SIDE {
        return Ok(Features::default());
    }
    let detector = OrbDetector {
        n_keypoints: options.max_keypoints,
        n_scales: options.levels.max(1),
        downscale: options.scale_factor,
        ini_fast_threshold: f32::from(options.fast_threshold) / 255.0,
        min_fast_threshold: f32::from(options.min_fast_threshold) / 255.0,
        ..OrbDetector::default()
    };
    let gray = kornia_image::Image::<u8, 1>::new(
        kornia_image::ImageSize {
            width: size.width as usize,
            height: size.height as usize,
        },
        image.gray(),
    )?;
    let orb = detector.detect_and_extract_u8(&gray)?;
    let mut keypoints = Vec::with_capacity(orb.len());
    let mut descriptors = Vec::with_capacity(orb.len());
    for (((xy, &angle), &octave), descriptor) in orb
        .keypoints_xy
        .iter()
        .zip(&orb.orientations)
        .zip(&orb.octaves)
        .zip(&orb.descriptors)
    {
        let keypoint = Keypoint {
            x: xy[0],
            y: xy[1],
            angle,
            octave,
        };
        let has_depth = image
            .pixel_near([keypoint.x, keypoint.y])
            .and_then(|p| image.depth_at(p))
            .is_some();
        if has_depth {
            keypoints.push(keypoint);
            descriptors.push(Descriptor(*descriptor));
        }
    }
    Ok(Features {
        keypoints,
        descriptors,
    })
}

/// The first bytes of a features file ([`encode_features`]).
pub const FEATURES_MAGIC: &[u8; 8] = b"MNRGBDF1";

/// A map's frames' features as bytes: the magic, the frame count, per frame its keypoint count
/// and each keypoint (x, y, angle as little-endian f32, octave, 32 descriptor bytes), then a
/// CRC-32 of all before it.
pub fn encode_features(frames: &[Features]) -> Vec<u8> {
    let mut out = Vec::with_capacity(16 + frames.iter().map(|f| 4 + 45 * f.len()).sum::<usize>());
    out.extend_from_slice(FEATURES_MAGIC);
    out.extend_from_slice(&(frames.len() as u32).to_le_bytes());
    for f in frames {
        out.extend_from_slice(&(f.len() as u32).to_le_bytes());
        for (k, d) in f.keypoints.iter().zip(&f.descriptors) {
            for v in [k.x, k.y, k.angle] {
                out.extend_from_slice(&v.to_le_bytes());
            }
            out.push(k.octave);
            out.extend_from_slice(&d.0);
        }
    }
    let crc = crc32fast::hash(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    out
}

/// The features [`encode_features`] wrote, or what is wrong with the bytes.
pub fn decode_features(bytes: &[u8]) -> Result<Vec<Features>, RgbdError> {
    let bad = |why: String| RgbdError::FeaturesFile(why);
    let body_len = bytes
        .len()
        .checked_sub(4)
        .filter(|&n| n >= 12)
        .ok_or_else(|| bad(format!("{} bytes is too short", bytes.len())))?;
    let (body, crc) = bytes.split_at(body_len);
    if &body[..8] != FEATURES_MAGIC {
        return Err(bad("not a features file (wrong magic)".into()));
    }
    let stored = u32::from_le_bytes([crc[0], crc[1], crc[2], crc[3]]);
    if crc32fast::hash(body) != stored {
        return Err(bad("checksum mismatch (the file is damaged)".into()));
    }
    let mut at = 8usize;
    let mut take = |n: usize| -> Result<&[u8], RgbdError> {
        let piece = body
            .get(at..at + n)
            .ok_or_else(|| bad(format!("truncated at byte {at}")))?;
        at += n;
        Ok(piece)
    };
    let u32_at = |b: &[u8]| u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    let f32_at = |b: &[u8]| f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    let frames = u32_at(take(4)?) as usize;
    let mut out = Vec::with_capacity(frames.min(1 << 16));
    for _ in 0..frames {
        let n = u32_at(take(4)?) as usize;
        let mut keypoints = Vec::with_capacity(n.min(1 << 16));
        let mut descriptors = Vec::with_capacity(n.min(1 << 16));
        for _ in 0..n {
            let k = take(45)?;
            keypoints.push(Keypoint {
                x: f32_at(&k[0..4]),
                y: f32_at(&k[4..8]),
                angle: f32_at(&k[8..12]),
                octave: k[12],
            });
            descriptors.push(Descriptor(std::array::from_fn(|i| k[13 + i])));
        }
        out.push(Features::new(keypoints, descriptors)?);
    }
    if at != body.len() {
        return Err(bad(format!("{} bytes after the last frame", body.len() - at)));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::Intrinsics;
    use mnav_core::ImageSize;

    /// A 160×120 image of a smooth random-looking texture (no two patches alike), with the depth
    /// of its left half missing.
    fn textured(width: u32, height: u32) -> RgbdImage {
        let mut rgb = Vec::new();
        let mut depth = Vec::new();
        for v in 0..height {
            for u in 0..width {
                let (x, y) = (u as f32, v as f32);
                let t = (x * 0.31).sin() * (y * 0.23).cos()
                    + (x * 0.07 + y * 0.11).sin()
                    + ((x * y) * 0.002).sin();
                let g = (128.0 + 60.0 * t).clamp(0.0, 255.0) as u8;
                rgb.extend_from_slice(&[g, g.wrapping_add(17), 255 - g]);
                depth.push(if u < width / 2 { f32::NAN } else { 2.0 });
            }
        }
        let k = Intrinsics::new(100.0, 100.0, width as f32 / 2.0, height as f32 / 2.0).unwrap();
        RgbdImage::new(ImageSize::new(width, height), rgb, depth, k).unwrap()
    }

    #[test]
    fn keypoints_have_depth_and_descriptors() {
        let image = textured(160, 120);
        let features = extract(&image, &FeatureOptions::default()).unwrap();
        assert!(features.len() > 20, "{} features", features.len());
        assert_eq!(features.keypoints().len(), features.descriptors().len());
        for k in features.keypoints() {
            assert!(k.x >= 79.5, "keypoint at {k:?} where there is no depth");
        }
        // Deterministic.
        assert_eq!(features, extract(&image, &FeatureOptions::default()).unwrap());
    }

    #[test]
    fn tiny_images_have_no_features() {
        let features = extract(&textured(40, 30), &FeatureOptions::default()).unwrap();
        assert!(features.is_empty());
    }

    #[test]
    fn features_round_trip_through_serde_and_keep_their_invariant() {
        let features = extract(&textured(160, 120), &FeatureOptions::default()).unwrap();
        let json = serde_json::to_string(&features).unwrap();
        let back: Features = serde_json::from_str(&json).unwrap();
        assert_eq!(back, features);
        let broken = r#"{"keypoints":[{"x":1.0,"y":2.0,"angle":0.0,"octave":0}],"descriptors":[]}"#;
        assert!(serde_json::from_str::<Features>(broken).is_err());
    }

    #[test]
    fn hamming_counts_differing_bits() {
        let a = Descriptor([0; 32]);
        let mut b = [0u8; 32];
        b[0] = 0b1011;
        b[31] = 0xff;
        assert_eq!(a.hamming(&Descriptor(b)), 11);
        assert_eq!(Descriptor(b).hamming(&Descriptor(b)), 0);
    }

    #[test]
    fn features_files_round_trip_and_damage_is_reported() {
        let frame = |n: usize, seed: u8| {
            let keypoints = (0..n)
                .map(|i| Keypoint {
                    x: i as f32 * 1.5,
                    y: 200.0 - i as f32,
                    angle: -0.25 * i as f32,
                    octave: (i % 5) as u8,
                })
                .collect();
            let descriptors = (0..n)
                .map(|i| Descriptor(std::array::from_fn(|b| (b as u8) ^ (i as u8) ^ seed)))
                .collect();
            Features::new(keypoints, descriptors).unwrap()
        };
        let frames = vec![frame(3, 1), frame(0, 2), frame(40, 3)];
        let bytes = encode_features(&frames);
        assert_eq!(decode_features(&bytes).unwrap(), frames);
        assert!(decode_features(&encode_features(&[])).unwrap().is_empty());
        let mut damaged = bytes.clone();
        damaged[30] ^= 1;
        assert!(
            decode_features(&damaged)
                .unwrap_err()
                .to_string()
                .contains("checksum")
        );
        assert!(decode_features(&bytes[..bytes.len() - 9]).is_err());
        assert!(
            decode_features(b"MNRGBDF0\0\0\0\0\0\0\0\0")
                .unwrap_err()
                .to_string()
                .contains("magic")
        );
    }
}
