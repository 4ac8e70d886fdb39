//! The binary map file (version 1): a fixed header, then flat little-endian arrays, CRC-32 protected.
//!
//! ```text
//! offset  field
//!      0  magic "MNAVMAP\0"
//!      8  version u32 (= 1)            12  flags u32 (bit 0: nodes merged)
//!     16  width u32                     20  height u32
//!     24  frames u32                    28  members u32
//!     32  nodes u32                     36  edges u32 (undirected)
//!     40  inter_edges u32               44  subsample u32
//!     48  intra strategy u8 (0 emst, 1 delaunay, 2 exhaustive), has_min_confidence u8, 2 zero bytes
//!     52  min_confidence f32            56  source_len u32 (UTF-8 bytes of the source label)
//!     60  payload_len u64               68  crc32 u32 of bytes 0..68 and of the payload
//!     72  payload:
//!         source label                          source_len bytes
//!         frame_offsets  u32 × (frames + 1)      members of frame f: offsets[f]..offsets[f+1]
//!         member_pixel   u32 × members           row-major pixel index, ascending within a frame
//!         member_point   f32 × 3 × members       3D point in that frame's camera frame
//!         member_node    u32 × members           only when merged (otherwise node = member)
//!         edge_offsets   u32 × (nodes + 1)       each undirected edge once, at its smaller node
//!         edge_targets   u32 × edges             larger node, ascending within a row
//!         edge_weights   f32 × edges             metres (0 for inter-frame edges)
//! ```
//! Loading checks the magic, version, length, checksum and every structural invariant, so a
//! truncated or corrupted file is refused with a message instead of producing a wrong map.

use std::path::Path;

use crate::CoreError;
use crate::geometry::ImageSize;
use crate::graph::{BuildOptions, BuildStats, CsrGraph, IntraStrategy, PixelMap};

const MAGIC: &[u8; 8] = b"MNAVMAP\0";
pub const MAP_FILE_VERSION: u32 = 1;
const HEADER_LEN: usize = 72;
const CRC_AT: usize = 68;

impl PixelMap {
    /// The map file's bytes.
    pub fn to_bytes(&self, source: &str) -> Vec<u8> {
        let frames = self.frame_count() as u32;
        let members = self.member_count() as u32;
        let nodes = self.node_count() as u32;
        let upper: Vec<(u32, u32, f32)> = self.graph.undirected_edges().collect();
        let mut payload = Vec::with_capacity(self.encoded_payload_len(source.len(), upper.len()));
        payload.extend_from_slice(source.as_bytes());
        put_u32s(&mut payload, &self.frame_offsets);
        put_u32s(&mut payload, &self.member_pixel);
        for p in &self.member_point {
            put_f32s(&mut payload, p);
        }
        if self.is_merged() {
            put_u32s(&mut payload, &self.member_node);
        }
        let mut edge_offsets = vec![0u32; nodes as usize + 1];
        for e in &upper {
            edge_offsets[e.0 as usize + 1] += 1;
        }
        for i in 0..nodes as usize {
            edge_offsets[i + 1] += edge_offsets[i];
        }
        put_u32s(&mut payload, &edge_offsets);
        for e in &upper {
            payload.extend_from_slice(&e.1.to_le_bytes());
        }
        for e in &upper {
            payload.extend_from_slice(&e.2.to_le_bytes());
        }

        let mut out = Vec::with_capacity(HEADER_LEN + payload.len());
        out.extend_from_slice(MAGIC);
        let flags = u32::from(self.is_merged());
        for v in [
            MAP_FILE_VERSION,
            flags,
            self.image_size.width,
            self.image_size.height,
            frames,
            members,
            nodes,
            upper.len() as u32,
            self.stats.inter_edges as u32,
            self.options.subsample as u32,
        ] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.push(self.options.intra_code());
        out.push(u8::from(self.options.min_confidence.is_some()));
        out.extend_from_slice(&[0, 0]);
        out.extend_from_slice(&self.options.min_confidence.unwrap_or(0.0).to_le_bytes());
        out.extend_from_slice(&(source.len() as u32).to_le_bytes());
        out.extend_from_slice(&(payload.len() as u64).to_le_bytes());
        let mut crc = crc32fast::Hasher::new();
        crc.update(&out);
        crc.update(&payload);
        out.extend_from_slice(&crc.finalize().to_le_bytes());
        out.extend_from_slice(&payload);
        out
    }

    fn encoded_payload_len(&self, source_len: usize, edges: usize) -> usize {
        let members = self.member_count();
        source_len
            + 4 * (self.frame_count() + 1)
            + 16 * members
            + if self.is_merged() { 4 * members } else { 0 }
            + 4 * (self.node_count() + 1)
            + 8 * edges
    }

    /// Writes the map file atomically (temporary file in the same folder, fsync, rename).
    pub fn save(&self, path: &Path, source: &str) -> Result<u64, CoreError> {
        let bytes = self.to_bytes(source);
        crate::atomic_write::write_atomic(path, &bytes).map_err(|source| CoreError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Ok(bytes.len() as u64)
    }

    /// Reads a map file; returns the map and its source label.
    pub fn load(path: &Path) -> Result<(PixelMap, String), CoreError> {
        let bytes = std::fs::read(path).map_err(|source| CoreError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_bytes(&bytes, path)
    }

    /// Parses map file bytes; `path` only names the file in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<(PixelMap, String), CoreError> {
        let path_buf = || path.to_path_buf();
        if bytes.len() < 8 || &bytes[..8] != MAGIC {
            if bytes.len() < 8 && MAGIC.starts_with(bytes) {
                return Err(CoreError::MapTruncated {
                    path: path_buf(),
                    found: bytes.len() as u64,
                    expected: HEADER_LEN as u64,
                });
            }
            return Err(CoreError::MapMagic { path: path_buf() });
        }
        if bytes.len() < HEADER_LEN {
            return Err(CoreError::MapTruncated {
                path: path_buf(),
                found: bytes.len() as u64,
                expected: HEADER_LEN as u64,
            });
        }
        let mut header = Reader {
            bytes: &bytes[..HEADER_LEN],
            at: 8,
        };
        let version = header.u32();
        if version != MAP_FILE_VERSION {
            return Err(CoreError::MapVersion {
                path: path_buf(),
                found: version,
                supported: MAP_FILE_VERSION,
            });
        }
        let flags = header.u32();
        let width = header.u32();
        let height = header.u32();
        let frames = header.u32() as usize;
        let members = header.u32() as usize;
        let nodes = header.u32() as usize;
        let edges = header.u32() as usize;
        let inter_edges = header.u32() as usize;
        let subsample = header.u32() as usize;
        let strategy_code = header.u8();
        let has_min_confidence = header.u8();
        header.at += 2;
        let min_confidence = header.f32();
        let source_len = header.u32() as usize;
        let payload_len = header.u64();
        let stored_crc = header.u32();
        let expected_len = HEADER_LEN as u64 + payload_len;
        if (bytes.len() as u64) < expected_len {
            return Err(CoreError::MapTruncated {
                path: path_buf(),
                found: bytes.len() as u64,
                expected: expected_len,
            });
        }
        let invalid = |reason: String| CoreError::MapInvalid {
            path: path_buf(),
            reason,
        };
        if bytes.len() as u64 > expected_len {
            return Err(invalid(format!(
                "{} bytes after the payload",
                bytes.len() as u64 - expected_len
            )));
        }
        let mut crc = crc32fast::Hasher::new();
        crc.update(&bytes[..CRC_AT]);
        crc.update(&bytes[HEADER_LEN..]);
        let found_crc = crc.finalize();
        if found_crc != stored_crc {
            return Err(CoreError::MapChecksum {
                path: path_buf(),
                found: found_crc,
                expected: stored_crc,
            });
        }
        let merged = flags & 1 == 1;
        if flags & !1 != 0 {
            return Err(invalid(format!("unknown flags {flags:#x}")));
        }
        let intra = IntraStrategy::from_code(strategy_code)
            .ok_or_else(|| invalid(format!("unknown intra-frame strategy code {strategy_code}")))?;
        let wanted = source_len as u64
            + 4 * (frames as u64 + 1)
            + 16 * members as u64
            + if merged { 4 * members as u64 } else { 0 }
            + 4 * (nodes as u64 + 1)
            + 8 * edges as u64;
        if wanted != payload_len {
            return Err(invalid(format!(
                "payload is {payload_len} bytes but its counts need {wanted}"
            )));
        }
        if !merged && nodes != members {
            return Err(invalid(format!(
                "{nodes} nodes but {members} members in an unmerged map"
            )));
        }
        let size = ImageSize::new(width, height);
        if width == 0 || height == 0 {
            return Err(invalid("zero image size".into()));
        }
        let mut r = Reader {
            bytes: &bytes[HEADER_LEN..],
            at: 0,
        };
        let source = String::from_utf8(r.take(source_len).to_vec())
            .map_err(|_| invalid("source label is not UTF-8".into()))?;
        let frame_offsets = r.u32s(frames + 1);
        let member_pixel = r.u32s(members);
        let member_point: Vec<[f32; 3]> = (0..members).map(|_| [r.f32(), r.f32(), r.f32()]).collect();
        let member_node = if merged { r.u32s(members) } else { Vec::new() };
        let edge_offsets = r.u32s(nodes + 1);
        let targets = r.u32s(edges);
        let weights: Vec<f32> = (0..edges).map(|_| r.f32()).collect();

        if frame_offsets.first() != Some(&0)
            || frame_offsets.last().map(|&v| v as usize) != Some(members)
            || frame_offsets.windows(2).any(|w| w[0] > w[1])
        {
            return Err(invalid("frame offsets are not a partition of the members".into()));
        }
        let pixel_count = size.pixel_count() as u64;
        for f in 0..frames {
            let px = &member_pixel[frame_offsets[f] as usize..frame_offsets[f + 1] as usize];
            if px.windows(2).any(|w| w[0] >= w[1]) || px.iter().any(|&p| p as u64 >= pixel_count) {
                return Err(invalid(format!(
                    "frame {f}: member pixels not ascending or outside the image"
                )));
            }
        }
        if member_node.iter().any(|&n| n as usize >= nodes) {
            return Err(invalid("a member refers to a node past the node count".into()));
        }
        if edge_offsets.first() != Some(&0)
            || edge_offsets.last().map(|&v| v as usize) != Some(edges)
            || edge_offsets.windows(2).any(|w| w[0] > w[1])
        {
            return Err(invalid("edge offsets are not monotone".into()));
        }
        let mut undirected = Vec::with_capacity(edges);
        for a in 0..nodes {
            for e in edge_offsets[a] as usize..edge_offsets[a + 1] as usize {
                let (b, w) = (targets[e], weights[e]);
                if b as usize >= nodes || b as usize <= a || !(w >= 0.0 && w.is_finite()) {
                    return Err(invalid(format!("edge {a}-{b} with weight {w} breaks the format")));
                }
                undirected.push((a as u32, b, w));
            }
        }
        let graph = CsrGraph::from_edges(nodes, &mut undirected);
        if graph.edge_count() != edges {
            return Err(invalid("duplicate edges".into()));
        }
        if inter_edges > edges {
            return Err(invalid("more inter-frame edges than edges".into()));
        }
        let options = BuildOptions {
            intra,
            subsample,
            merge: merged,
            min_confidence: (has_min_confidence != 0).then_some(min_confidence),
        };
        let stats = BuildStats {
            correspondences: 0,
            dropped_invalid: 0,
            members,
            inter_edges,
            intra_edges: edges - inter_edges,
        };
        let map = PixelMap {
            image_size: size,
            options,
            frame_offsets,
            member_pixel,
            member_point,
            member_node,
            graph,
            stats,
        };
        Ok((map, source))
    }
}

impl BuildOptions {
    fn intra_code(&self) -> u8 {
        IntraStrategy::ALL
            .iter()
            .position(|s| *s == self.intra)
            .unwrap_or(0) as u8
    }
}

fn put_u32s(out: &mut Vec<u8>, values: &[u32]) {
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
}

fn put_f32s(out: &mut Vec<u8>, values: &[f32]) {
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
}

/// Reads little-endian values from a slice whose length was checked beforehand.
struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn take(&mut self, n: usize) -> &[u8] {
        let s = &self.bytes[self.at..self.at + n];
        self.at += n;
        s
    }
    fn u8(&mut self) -> u8 {
        self.take(1)[0]
    }
    fn u32(&mut self) -> u32 {
        let b = self.take(4);
        u32::from_le_bytes([b[0], b[1], b[2], b[3]])
    }
    fn u64(&mut self) -> u64 {
        let lo = self.u32() as u64;
        let hi = self.u32() as u64;
        lo | (hi << 32)
    }
    fn f32(&mut self) -> f32 {
        f32::from_bits(self.u32())
    }
    fn u32s(&mut self, n: usize) -> Vec<u32> {
        (0..n).map(|_| self.u32()).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::{SceneSpec, synthetic_teach_run};

    fn maps() -> Vec<PixelMap> {
        let scene = synthetic_teach_run(&SceneSpec::small(6));
        let mut out = Vec::new();
        for intra in IntraStrategy::ALL {
            for merge in [false, true] {
                let opts = BuildOptions {
                    intra,
                    merge,
                    min_confidence: Some(1.5),
                    subsample: 3,
                };
                out.push(PixelMap::build(&scene.run, &opts).unwrap());
            }
        }
        out
    }

    #[test]
    fn round_trip_is_exact() {
        let dir = tempfile::tempdir().unwrap();
        let dir = dir.path();
        for (i, map) in maps().into_iter().enumerate() {
            let path = dir.join(format!("m{i}.mnavmap"));
            let bytes = map.save(&path, "bundle/here").unwrap();
            let (back, source) = PixelMap::load(&path).unwrap();
            assert_eq!(source, "bundle/here");
            assert_eq!(bytes, std::fs::metadata(&path).unwrap().len());
            // Build-time counters that are not stored come back as zero; everything else is equal.
            let mut expected = map.clone();
            expected.stats.correspondences = 0;
            expected.stats.dropped_invalid = 0;
            assert_eq!(back, expected);
        }
    }

    #[test]
    fn header_layout_is_pinned() {
        let map = &maps()[0];
        let bytes = map.to_bytes("");
        assert_eq!(&bytes[..8], b"MNAVMAP\0");
        assert_eq!(u32::from_le_bytes(bytes[8..12].try_into().unwrap()), 1);
        assert_eq!(u32::from_le_bytes(bytes[16..20].try_into().unwrap()), 64);
        assert_eq!(u32::from_le_bytes(bytes[20..24].try_into().unwrap()), 48);
        assert_eq!(u32::from_le_bytes(bytes[24..28].try_into().unwrap()), 6);
        assert_eq!(
            u32::from_le_bytes(bytes[32..36].try_into().unwrap()) as usize,
            map.node_count()
        );
        assert_eq!(
            u32::from_le_bytes(bytes[36..40].try_into().unwrap()) as usize,
            map.edge_count()
        );
        let payload = u64::from_le_bytes(bytes[60..68].try_into().unwrap()) as usize;
        assert_eq!(bytes.len(), HEADER_LEN + payload);
        // 4 bytes per frame offset, 16 per member (pixel + point), 4 per node offset, 8 per edge.
        let expected =
            4 * (6 + 1) + 16 * map.member_count() + 4 * (map.node_count() + 1) + 8 * map.edge_count();
        assert_eq!(payload, expected);
    }

    #[test]
    fn truncated_and_corrupted_files_are_refused() {
        let map = &maps()[1];
        let bytes = map.to_bytes("src");
        let path = Path::new("test.mnavmap");
        for cut in [
            0,
            3,
            8,
            40,
            HEADER_LEN - 1,
            HEADER_LEN,
            bytes.len() / 2,
            bytes.len() - 1,
        ] {
            let err = PixelMap::from_bytes(&bytes[..cut], path).unwrap_err();
            assert!(
                matches!(err, CoreError::MapTruncated { .. }),
                "cut at {cut}: {err}"
            );
            assert!(err.to_string().contains("test.mnavmap"));
        }
        let mut extra = bytes.clone();
        extra.push(0);
        assert!(matches!(
            PixelMap::from_bytes(&extra, path),
            Err(CoreError::MapInvalid { .. })
        ));
        for at in [HEADER_LEN + 1, bytes.len() / 2, bytes.len() - 1, 20, 70] {
            let mut bad = bytes.clone();
            bad[at] ^= 0x40;
            let err = PixelMap::from_bytes(&bad, path).unwrap_err();
            assert!(
                matches!(
                    err,
                    CoreError::MapChecksum { .. } | CoreError::MapTruncated { .. }
                ),
                "flip at {at}: {err}"
            );
        }
        let mut wrong_magic = bytes.clone();
        wrong_magic[0] = b'X';
        assert!(matches!(
            PixelMap::from_bytes(&wrong_magic, path),
            Err(CoreError::MapMagic { .. })
        ));
        let mut future = bytes.clone();
        future[8] = 2;
        let err = PixelMap::from_bytes(&future, path).unwrap_err();
        assert!(err.to_string().contains("version 2"), "{err}");
    }

    #[test]
    fn structural_lies_are_caught_even_with_a_valid_checksum() {
        let map = &maps()[0];
        let mut bytes = map.to_bytes("");
        // Point the first edge at a node that does not exist, then fix the checksum.
        let edges_at = bytes.len() - 8 * map.edge_count();
        bytes[edges_at..edges_at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        let mut crc = crc32fast::Hasher::new();
        crc.update(&bytes[..CRC_AT]);
        crc.update(&bytes[HEADER_LEN..]);
        let c = crc.finalize();
        bytes[CRC_AT..HEADER_LEN].copy_from_slice(&c.to_le_bytes());
        let err = PixelMap::from_bytes(&bytes, Path::new("x")).unwrap_err();
        assert!(matches!(err, CoreError::MapInvalid { .. }), "{err}");
    }
}
