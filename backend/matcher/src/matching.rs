//! Fast reciprocal nearest-neighbour matching of dense descriptor maps (MASt3R `fast_reciprocal_NNs`).
//!
//! Seeds on a grid at `S/2 + kS` in image 1 alternate nearest-neighbour look-ups (image 1 → 2 → 1)
//! for at most `max_iter` rounds. A seed retires as soon as a look-up returns the same pixel as in the
//! previous round; its pair is then a mutual nearest neighbour. Only retired seeds are kept, deduplicated
//! and sorted by (index in image 1, index in image 2). Nearest neighbour means the maximum dot product
//! (for unit descriptors the same as minimum L2 distance), computed brute force: a block of queries
//! against all targets in a register-tiled loop that keeps a running argmax (first index wins ties),
//! split across threads. Look-ups are memoised per pixel, so repeated query pixels cost nothing.
//!
//! [`sparse_ga_correspondences`] is the symmetric variant of MASt3R's sparse global alignment: both
//! directions on both forward passes, merged, with `conf = sqrt(desc_conf1 · desc_conf2)`.

use std::collections::HashMap;

use candle_core::{Device, Tensor};

/// Errors of the matcher.
#[derive(Debug, thiserror::Error)]
pub enum MatchError {
    /// A descriptor map's buffer does not match its stated shape.
    #[error("descriptor map {height}x{width}x{dim} needs {expected} values, got {got}")]
    BadShape {
        /// Height.
        height: usize,
        /// Width.
        width: usize,
        /// Descriptor dimension.
        dim: usize,
        /// Expected buffer length.
        expected: usize,
        /// Actual buffer length.
        got: usize,
    },
    /// Two maps with different descriptor dimensions.
    #[error("descriptor dimensions differ: {0} vs {1}")]
    DimMismatch(usize, usize),
    /// A candle operation of the gemm search failed.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    /// Invalid option.
    #[error("invalid option: {0}")]
    BadOption(String),
    /// Another search implementation ([`DescriptorSearch`]) failed.
    #[error("descriptor search: {0}")]
    Search(String),
}

/// Another implementation of the nearest-neighbour look-ups (a GPU, say), used by
/// [`fast_reciprocal_nns_with`]: it must give the same answers as the built-in search (largest dot
/// product, summed over the dimensions in order with fused multiply-adds; the smallest index on
/// ties).
pub trait DescriptorSearch: Sync {
    /// Readies one map's descriptors for many look-ups.
    fn prepare<'a>(&'a self, targets: &DescMap<'a>) -> Result<Box<dyn PreparedSearch + 'a>>;
}

/// Look-ups into one prepared map ([`DescriptorSearch::prepare`]).
pub trait PreparedSearch: Sync {
    /// For each query (`dim` floats each, concatenated), the index of its nearest target.
    fn nearest(&self, queries: &[f32]) -> Result<Vec<usize>>;
}

/// Result alias of this module.
pub type Result<T> = std::result::Result<T, MatchError>;

/// A channels-last descriptor map `[H, W, dim]` (row-major pixels, `y` slow).
#[derive(Debug, Clone, Copy)]
pub struct DescMap<'a> {
    /// Height in pixels.
    pub height: usize,
    /// Width in pixels.
    pub width: usize,
    /// Descriptor dimension.
    pub dim: usize,
    /// `height · width · dim` values.
    pub data: &'a [f32],
}

impl<'a> DescMap<'a> {
    /// Wraps a buffer, checking its length.
    pub fn new(height: usize, width: usize, dim: usize, data: &'a [f32]) -> Result<Self> {
        let m = Self {
            height,
            width,
            dim,
            data,
        };
        m.check()?;
        Ok(m)
    }

    fn check(&self) -> Result<()> {
        let expected = self.height * self.width * self.dim;
        if self.data.len() != expected || self.dim == 0 {
            return Err(MatchError::BadShape {
                height: self.height,
                width: self.width,
                dim: self.dim,
                expected,
                got: self.data.len(),
            });
        }
        Ok(())
    }

    fn len(&self) -> usize {
        self.height * self.width
    }
}

/// Options of [`fast_reciprocal_nns`] and [`sparse_ga_correspondences`].
#[derive(Debug, Clone, PartialEq)]
pub struct MatchOptions {
    /// Seed grid step `S` (seeds at `S/2 + kS`); 8 by default.
    pub subsample: usize,
    /// Maximum number of alternating rounds; 10 by default.
    pub max_iter: usize,
    /// Drop matches within this many pixels of any border of either image (the MASt3R README
    /// example uses 3). `None` keeps all.
    pub border: Option<usize>,
    /// Symmetric variant only: drop matches whose `conf` is below this.
    pub min_conf: Option<f32>,
    /// Worker threads of the [`NnBackend::Loop`] search; `0` means all available cores.
    pub threads: usize,
    /// How the brute-force similarity search is computed.
    pub backend: NnBackend,
}

/// Brute-force search implementation (both give the maximum dot product, first index on ties).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum NnBackend {
    /// A portable register-tiled loop with a fused running argmax (no similarity matrix is
    /// stored), split across `threads` threads. The faster one for 24-dim descriptors.
    #[default]
    Loop,
    /// Blocks of targets × blocks of queries as candle matrix products, each followed by a
    /// running argmax (memory-bound for small descriptor dimensions).
    Gemm,
}

impl Default for MatchOptions {
    fn default() -> Self {
        Self {
            subsample: 8,
            max_iter: 10,
            border: None,
            min_conf: None,
            threads: 0,
            backend: NnBackend::Loop,
        }
    }
}

/// Matches between two images: flat pixel indices and `(x, y)` coordinates, sorted by
/// `(idx1, idx2)`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Matches {
    /// Flat indices `y · W1 + x` in image 1.
    pub idx1: Vec<usize>,
    /// Flat indices `y · W2 + x` in image 2.
    pub idx2: Vec<usize>,
    /// `(x, y)` in image 1.
    pub xy1: Vec<[usize; 2]>,
    /// `(x, y)` in image 2.
    pub xy2: Vec<[usize; 2]>,
}

impl Matches {
    /// Number of matches.
    pub fn len(&self) -> usize {
        self.idx1.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.idx1.is_empty()
    }

    fn from_pairs(pairs: &[(usize, usize)], w1: usize, w2: usize) -> Self {
        Self {
            idx1: pairs.iter().map(|p| p.0).collect(),
            idx2: pairs.iter().map(|p| p.1).collect(),
            xy1: pairs.iter().map(|p| [p.0 % w1, p.0 / w1]).collect(),
            xy2: pairs.iter().map(|p| [p.1 % w2, p.1 / w2]).collect(),
        }
    }

    fn keep(&mut self, keep: &[bool]) {
        let mut k = keep.iter();
        self.idx1.retain(|_| k.next().copied().unwrap_or(false));
        let mut k = keep.iter();
        self.idx2.retain(|_| k.next().copied().unwrap_or(false));
        let mut k = keep.iter();
        self.xy1.retain(|_| k.next().copied().unwrap_or(false));
        let mut k = keep.iter();
        self.xy2.retain(|_| k.next().copied().unwrap_or(false));
    }

    fn border_mask(&self, b: usize, hw1: (usize, usize), hw2: (usize, usize)) -> Vec<bool> {
        let inside = |xy: &[usize; 2], (h, w): (usize, usize)| {
            xy[0] >= b && xy[0] + b < w && xy[1] >= b && xy[1] + b < h
        };
        self.xy1
            .iter()
            .zip(&self.xy2)
            .map(|(a, c)| inside(a, hw1) && inside(c, hw2))
            .collect()
    }
}

/// Symmetric matches with a confidence per match.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SymmetricMatches {
    /// The matches, sorted by `(idx1, idx2)`.
    pub matches: Matches,
    /// `sqrt(desc_conf1 · desc_conf2)` at the first occurrence of each match.
    pub conf: Vec<f32>,
}

/// Descriptors and descriptor confidence of one image from one forward pass.
#[derive(Debug, Clone, Copy)]
pub struct ViewFeatures<'a> {
    /// Descriptors.
    pub desc: DescMap<'a>,
    /// `[H, W]` descriptor confidence.
    pub desc_conf: &'a [f32],
}

/// Register tile: queries per tile and targets per chunk (one AVX-512 register of targets). 16
/// queries give 16 independent fused multiply-add chains, enough to hide their latency on both FMA
/// ports (4: 0.60 s, 8: 0.39 s, 12: 0.34 s, 16: 0.31 s, 24: 0.35 s per 512x384 pair, 2026-12-13).
/// The result does not depend on either: each dot product is summed over `k` in order, and ties
/// go to the smallest index.
const QT: usize = 16;
const LANES: usize = 16;

/// `a·b + c`, fused where the instruction set has it: one rounding instead of two, and one
/// instruction in the search's dependency chains.
#[inline(always)]
fn madd<S: pulp::Simd>(a: f32, b: f32, c: f32) -> f32 {
    if S::IS_SCALAR { a * b + c } else { a.mul_add(b, c) }
}

/// One block of queries, as a `pulp` kernel (generic over the instruction set, so that the plain
/// loops of the search vectorise with AVX-512 / AVX2; the crate is built for baseline x86-64).
struct SearchBlock<'s, 'a> {
    index: &'s NnIndex<'a>,
    queries: &'s [f32],
    out: &'s mut [usize],
}

impl pulp::WithSimd for SearchBlock<'_, '_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, simd: S) {
        self.index.search_block_body(simd, self.queries, self.out)
    }
}

/// Brute-force maximum-dot-product search over one descriptor map, with memoisation.
struct NnIndex<'a> {
    map: DescMap<'a>,
    /// Full chunks of `LANES` targets, transposed: `[chunk][d][lane]`.
    packed: Vec<f32>,
    full_chunks: usize,
    cache: HashMap<usize, usize>,
    threads: usize,
    backend: NnBackend,
    /// `[N, dim]` targets for the gemm backend.
    targets: Option<Tensor>,
    /// Another implementation doing the look-ups instead.
    external: Option<Box<dyn PreparedSearch + 'a>>,
}

/// Targets per gemm block and queries per gemm block (a block's similarities stay in cache).
const GEMM_TB: usize = 4096;
const GEMM_QB: usize = 128;

impl<'a> NnIndex<'a> {
    /// Look-ups by another implementation (nothing packed here).
    fn external(map: DescMap<'a>, threads: usize, search: &'a dyn DescriptorSearch) -> Result<Self> {
        Ok(Self {
            map,
            packed: Vec::new(),
            full_chunks: 0,
            cache: HashMap::new(),
            threads,
            backend: NnBackend::Loop,
            targets: None,
            external: Some(search.prepare(&map)?),
        })
    }

    fn new(map: DescMap<'a>, threads: usize, backend: NnBackend) -> Result<Self> {
        let d = map.dim;
        if backend == NnBackend::Gemm {
            let targets = Tensor::from_slice(map.data, (map.len(), d), &Device::Cpu)?;
            return Ok(Self {
                map,
                packed: Vec::new(),
                full_chunks: 0,
                cache: HashMap::new(),
                threads,
                backend,
                targets: Some(targets),
                external: None,
            });
        }
        let full_chunks = map.len() / LANES;
        let mut packed = vec![0f32; full_chunks * d * LANES];
        for c in 0..full_chunks {
            for l in 0..LANES {
                let src = &map.data[(c * LANES + l) * d..(c * LANES + l + 1) * d];
                for (k, v) in src.iter().enumerate() {
                    packed[(c * d + k) * LANES + l] = *v;
                }
            }
        }
        Ok(Self {
            map,
            packed,
            full_chunks,
            cache: HashMap::new(),
            threads,
            backend,
            targets: None,
            external: None,
        })
    }

    /// Gemm backend: `[TB, dim] x [dim, QB]` similarity blocks with a running argmax per query.
    fn search_gemm(&self, targets: &Tensor, queries: &[f32]) -> Result<Vec<usize>> {
        let d = self.map.dim;
        let nq = queries.len() / d;
        let n = self.map.len();
        let mut out = Vec::with_capacity(nq);
        for qblk in queries.chunks(GEMM_QB * d) {
            let qb = qblk.len() / d;
            let qt = Tensor::from_slice(qblk, (qb, d), &Device::Cpu)?
                .t()?
                .contiguous()?;
            let mut best_v = vec![f32::NEG_INFINITY; qb];
            let mut best_i = vec![0usize; qb];
            let mut start = 0;
            while start < n {
                let len = GEMM_TB.min(n - start);
                let sim = targets.narrow(0, start, len)?.matmul(&qt)?; // [len, qb]
                let sim = sim.flatten_all()?.to_vec1::<f32>()?;
                for (r, row) in sim.chunks_exact(qb).enumerate() {
                    for ((bv, bi), &v) in best_v.iter_mut().zip(best_i.iter_mut()).zip(row) {
                        if v > *bv {
                            *bv = v;
                            *bi = start + r;
                        }
                    }
                }
                start += len;
            }
            out.extend(best_i);
        }
        Ok(out)
    }

    /// Nearest neighbours in this map of the given query vectors (`dim` each, concatenated).
    fn search(&self, queries: &[f32]) -> Vec<usize> {
        let d = self.map.dim;
        let nq = queries.len() / d;
        let mut out = vec![0usize; nq];
        let threads = self.threads.max(1).min(nq.div_ceil(QT)).max(1);
        if threads <= 1 {
            self.search_block(queries, &mut out);
            return out;
        }
        let per = nq.div_ceil(threads).div_ceil(QT) * QT;
        std::thread::scope(|s| {
            for (qchunk, ochunk) in queries.chunks(per * d).zip(out.chunks_mut(per)) {
                s.spawn(move || self.search_block(qchunk, ochunk));
            }
        });
        out
    }

    /// [`Self::search_block_body`] compiled for the widest instruction set the CPU has.
    fn search_block(&self, queries: &[f32], out: &mut [usize]) {
        crate::kernels::widest(SearchBlock {
            index: self,
            queries,
            out,
        })
    }

    #[inline(always)]
    fn search_block_body<S: pulp::Simd>(&self, simd: S, queries: &[f32], out: &mut [usize]) {
        let d = self.map.dim;
        // Vectors per chunk of LANES targets (1 with AVX-512, 2 with AVX2, LANES without SIMD).
        let per = LANES / S::F32_LANES.clamp(1, LANES);
        for (qt, ot) in queries.chunks(QT * d).zip(out.chunks_mut(QT)) {
            let n = ot.len();
            let mut q = vec![0f32; QT * d];
            q[..n * d].copy_from_slice(&qt[..n * d]);
            // Queries transposed to [k][query], so each step broadcasts from one small array.
            let qk: Vec<[f32; QT]> = (0..d).map(|k| std::array::from_fn(|i| q[i * d + k])).collect();
            let mut best_v = [[f32::NEG_INFINITY; LANES]; QT];
            let mut best_c = [[0u32; LANES]; QT];
            for (c, t) in self.packed.chunks_exact(d * LANES).enumerate() {
                let c = simd.splat_u32s(c as u32);
                for v in 0..per {
                    // QT independent chains of fused multiply-adds over the descriptor dimension.
                    let mut acc = [simd.splat_f32s(0.0); QT];
                    for (k, qv) in qk.iter().enumerate() {
                        let (tv, _) = S::as_simd_f32s(&t[k * LANES..][..LANES]);
                        let tv = tv[v];
                        for i in 0..QT {
                            acc[i] = simd.mul_add_e_f32s(simd.splat_f32s(qv[i]), tv, acc[i]);
                        }
                    }
                    for i in 0..QT {
                        let bv = &mut S::as_mut_simd_f32s(&mut best_v[i]).0[v];
                        let bc = &mut S::as_mut_simd_u32s(&mut best_c[i]).0[v];
                        let better = simd.greater_than_f32s(acc[i], *bv);
                        *bv = simd.select_f32s(better, acc[i], *bv);
                        *bc = simd.select_u32s(better, c, *bc);
                    }
                }
            }
            for i in 0..n {
                // Reduce lanes: max value, smallest index among equals.
                let mut bv = f32::NEG_INFINITY;
                let mut bi = usize::MAX;
                for l in 0..LANES {
                    if self.full_chunks == 0 {
                        break;
                    }
                    let idx = best_c[i][l] as usize * LANES + l;
                    let v = best_v[i][l];
                    if v > bv || (v == bv && idx < bi) {
                        bv = v;
                        bi = idx;
                    }
                }
                // Tail targets (after the full chunks), same accumulation order.
                let qi = &q[i * d..(i + 1) * d];
                for j in self.full_chunks * LANES..self.map.len() {
                    let tv = &self.map.data[j * d..(j + 1) * d];
                    let mut s = 0f32;
                    for k in 0..d {
                        s = madd::<S>(qi[k], tv[k], s);
                    }
                    if s > bv || bi == usize::MAX {
                        bv = s;
                        bi = j;
                    }
                }
                ot[i] = if bi == usize::MAX { 0 } else { bi };
            }
        }
    }

    /// Nearest neighbours in this map of the given pixels of `other`, memoised by pixel.
    fn query(&mut self, other: &DescMap<'_>, pixels: &[usize]) -> Result<Vec<usize>> {
        let d = self.map.dim;
        let mut todo: Vec<usize> = pixels
            .iter()
            .copied()
            .filter(|p| !self.cache.contains_key(p))
            .collect();
        todo.sort_unstable();
        todo.dedup();
        if !todo.is_empty() {
            let mut qs = Vec::with_capacity(todo.len() * d);
            for &p in &todo {
                qs.extend_from_slice(&other.data[p * d..(p + 1) * d]);
            }
            let nn = match (&self.external, &self.backend, &self.targets) {
                (Some(external), _, _) => external.nearest(&qs)?,
                (None, NnBackend::Gemm, Some(t)) => self.search_gemm(t, &qs)?,
                _ => self.search(&qs),
            };
            if nn.len() != todo.len() || nn.iter().any(|&i| i >= self.map.len()) {
                return Err(MatchError::Search(format!(
                    "{} answers for {} queries, or an index beyond the {} targets",
                    nn.len(),
                    todo.len(),
                    self.map.len()
                )));
            }
            self.cache.extend(todo.iter().copied().zip(nn));
        }
        Ok(pixels
            .iter()
            .map(|p| self.cache.get(p).copied().unwrap_or(0))
            .collect())
    }
}

fn thread_count(opts: &MatchOptions) -> usize {
    if opts.threads > 0 {
        opts.threads
    } else {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    }
}

/// Converged reciprocal pairs `(idx1, idx2)`, deduplicated and sorted.
fn reciprocal_pairs(
    d1: &DescMap<'_>,
    d2: &DescMap<'_>,
    opts: &MatchOptions,
    external: Option<&dyn DescriptorSearch>,
) -> Result<Vec<(usize, usize)>> {
    d1.check()?;
    d2.check()?;
    if d1.dim != d2.dim {
        return Err(MatchError::DimMismatch(d1.dim, d2.dim));
    }
    if opts.subsample == 0 {
        return Err(MatchError::BadOption("subsample must be positive".into()));
    }
    let s = opts.subsample;
    let mut xy1: Vec<usize> = (s / 2..d1.height)
        .step_by(s)
        .flat_map(|y| (s / 2..d1.width).step_by(s).map(move |x| y * d1.width + x))
        .collect();
    xy1.sort_unstable();
    xy1.dedup();
    if xy1.is_empty() || d2.len() == 0 {
        return Ok(Vec::new());
    }
    let threads = thread_count(opts);
    let (mut tree1, mut tree2) = match external {
        Some(search) => (
            NnIndex::external(*d1, threads, search)?,
            NnIndex::external(*d2, threads, search)?,
        ),
        None => (
            NnIndex::new(*d1, threads, opts.backend)?,
            NnIndex::new(*d2, threads, opts.backend)?,
        ),
    };
    let n = xy1.len();
    let mut xy2 = vec![usize::MAX; n];
    let mut old1 = xy1.clone();
    let mut old2 = xy2.clone();
    let mut notyet = vec![true; n];
    let mut niter = 0;
    while notyet.iter().any(|&b| b) {
        let active: Vec<usize> = (0..n).filter(|&i| notyet[i]).collect();
        let q: Vec<usize> = active.iter().map(|&i| xy1[i]).collect();
        for (&i, nn) in active.iter().zip(tree2.query(d1, &q)?) {
            xy2[i] = nn;
            if old2[i] == nn {
                notyet[i] = false;
            }
        }
        let active: Vec<usize> = (0..n).filter(|&i| notyet[i]).collect();
        let q: Vec<usize> = active.iter().map(|&i| xy2[i]).collect();
        for (&i, nn) in active.iter().zip(tree1.query(d2, &q)?) {
            xy1[i] = nn;
            if old1[i] == nn {
                notyet[i] = false;
            }
        }
        niter += 1;
        if niter >= opts.max_iter {
            break;
        }
        old1.copy_from_slice(&xy1);
        old2.copy_from_slice(&xy2);
    }
    let mut pairs: Vec<(usize, usize)> = (0..n).filter(|&i| !notyet[i]).map(|i| (xy1[i], xy2[i])).collect();
    pairs.sort_unstable();
    pairs.dedup();
    Ok(pairs)
}

/// Fast reciprocal nearest neighbours from image 1 seeds (MASt3R README call, `dist='dot'`).
///
/// `opts.border` applies the border filter; `opts.min_conf` is ignored (no confidences here).
pub fn fast_reciprocal_nns(desc1: &DescMap<'_>, desc2: &DescMap<'_>, opts: &MatchOptions) -> Result<Matches> {
    fast_reciprocal_nns_on(desc1, desc2, opts, None)
}

/// [`fast_reciprocal_nns`] with the look-ups done by `search` (e.g. on a GPU).
pub fn fast_reciprocal_nns_with(
    desc1: &DescMap<'_>,
    desc2: &DescMap<'_>,
    opts: &MatchOptions,
    search: &dyn DescriptorSearch,
) -> Result<Matches> {
    fast_reciprocal_nns_on(desc1, desc2, opts, Some(search))
}

fn fast_reciprocal_nns_on(
    desc1: &DescMap<'_>,
    desc2: &DescMap<'_>,
    opts: &MatchOptions,
    search: Option<&dyn DescriptorSearch>,
) -> Result<Matches> {
    let pairs = reciprocal_pairs(desc1, desc2, opts, search)?;
    let mut m = Matches::from_pairs(&pairs, desc1.width, desc2.width);
    if let Some(b) = opts.border {
        let keep = m.border_mask(b, (desc1.height, desc1.width), (desc2.height, desc2.width));
        m.keep(&keep);
    }
    Ok(m)
}

/// Symmetric correspondences of MASt3R's sparse global alignment (`extract_correspondences`).
///
/// `v11`/`v21`: images 1 and 2 from model(image1, image2) (heads 1 and 2); `v22`/`v12`: images 2
/// and 1 from model(image2, image1) (heads 1 and 2). Matches of both directions on both passes are
/// concatenated in the order (pass 12: 1→2, 2→1; pass 21: 1→2, 2→1), deduplicated keeping the first
/// occurrence, sorted by `(idx1, idx2)`, and given `conf = sqrt(desc_conf1 · desc_conf2)` of that
/// occurrence's pass. Then `opts.min_conf` and `opts.border` filter.
pub fn sparse_ga_correspondences(
    v11: &ViewFeatures<'_>,
    v21: &ViewFeatures<'_>,
    v22: &ViewFeatures<'_>,
    v12: &ViewFeatures<'_>,
    opts: &MatchOptions,
) -> Result<SymmetricMatches> {
    for v in [v11, v21, v22, v12] {
        v.desc.check()?;
        if v.desc_conf.len() != v.desc.len() {
            return Err(MatchError::BadShape {
                height: v.desc.height,
                width: v.desc.width,
                dim: 1,
                expected: v.desc.len(),
                got: v.desc_conf.len(),
            });
        }
    }
    let (h1, w1) = (v11.desc.height, v11.desc.width);
    let (h2, w2) = (v21.desc.height, v21.desc.width);
    if (v12.desc.height, v12.desc.width) != (h1, w1) || (v22.desc.height, v22.desc.width) != (h2, w2) {
        return Err(MatchError::BadOption(
            "the two passes disagree on image sizes".into(),
        ));
    }
    // (idx1, idx2, conf) in concatenation order.
    let mut all: Vec<(usize, usize, f32)> = Vec::new();
    for (a, b) in [(v11, v21), (v12, v22)] {
        let ab = reciprocal_pairs(&a.desc, &b.desc, opts, None)?;
        let ba = reciprocal_pairs(&b.desc, &a.desc, opts, None)?;
        let conf = |i1: usize, i2: usize| (a.desc_conf[i1] * b.desc_conf[i2]).sqrt();
        all.extend(ab.iter().map(|&(i1, i2)| (i1, i2, conf(i1, i2))));
        all.extend(ba.iter().map(|&(i2, i1)| (i1, i2, conf(i1, i2))));
    }
    // Stable sort keeps the first occurrence first within equal keys.
    all.sort_by_key(|t| (t.0, t.1));
    all.dedup_by_key(|t| (t.0, t.1));
    if let Some(c) = opts.min_conf {
        all.retain(|t| t.2 >= c);
    }
    let pairs: Vec<(usize, usize)> = all.iter().map(|t| (t.0, t.1)).collect();
    let mut out = SymmetricMatches {
        matches: Matches::from_pairs(&pairs, w1, w2),
        conf: all.iter().map(|t| t.2).collect(),
    };
    if let Some(b) = opts.border {
        let keep = out.matches.border_mask(b, (h1, w1), (h2, w2));
        out.matches.keep(&keep);
        let mut k = keep.iter();
        out.conf.retain(|_| k.next().copied().unwrap_or(false));
    }
    Ok(out)
}

/// Smooth unit descriptors for benchmarks and tests: a sum of sinusoids of (x + shift, y) plus small hashed noise.
pub fn synthetic_descriptors(h: usize, w: usize, dim: usize, shift: f32, seed: u64) -> Vec<f32> {
    let mut s = seed;
    let mut rnd = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 40) as f32 / (1u64 << 24) as f32 - 0.5
    };
    let mut out = Vec::with_capacity(h * w * dim);
    for y in 0..h {
        for x in 0..w {
            let start = out.len();
            for k in 0..dim {
                let fx = 0.013 * (k as f32 + 1.0);
                let fy = 0.017 * ((k * 7 % dim) as f32 + 1.0);
                let v = ((x as f32 + shift) * fx + k as f32).sin() + (y as f32 * fy).cos() + 0.05 * rnd();
                out.push(v);
            }
            let n = out[start..].iter().map(|v| v * v).sum::<f32>().sqrt();
            out[start..].iter_mut().for_each(|v| *v /= n);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn random_unit(n: usize, d: usize, mut seed: u64) -> Vec<f32> {
        let mut next = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        };
        let mut out: Vec<f32> = (0..n * d).map(|_| next()).collect();
        for v in out.chunks_exact_mut(d) {
            let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
            v.iter_mut().for_each(|x| *x /= norm);
        }
        out
    }

    /// The register-tiled search on every instruction set this CPU has (and the scalar fallback)
    /// against an f64 brute-force argmax: same answer unless the best two are within rounding.
    #[test]
    fn search_kernel_finds_the_brute_force_argmax_on_every_instruction_set() {
        let d = 24;
        // Targets: full chunks plus a tail; queries: full tiles plus a partial one.
        let n = LANES * 37 + 5;
        let targets = random_unit(n, d, 0x1234_5678);
        let queries = random_unit(QT * 3 + 5, d, 0x9abc_def0);
        let map = DescMap::new(1, n, d, &targets).unwrap();
        let index = NnIndex::new(map, 1, NnBackend::Loop).unwrap();
        let dots = |q: &[f32]| -> Vec<f64> {
            targets
                .chunks_exact(d)
                .map(|t| t.iter().zip(q).map(|(a, b)| f64::from(*a) * f64::from(*b)).sum())
                .collect()
        };
        let check = |isa: &str, got: &[usize]| {
            for (qi, q) in queries.chunks_exact(d).enumerate() {
                let s = dots(q);
                let best = (0..n).fold(0, |b, j| if s[j] > s[b] { j } else { b });
                assert!(
                    got[qi] == best || (s[best] - s[got[qi]]).abs() < 1e-6,
                    "{isa}: query {qi} got {} ({}) instead of {best} ({})",
                    got[qi],
                    s[got[qi]],
                    s[best]
                );
            }
        };
        let nq = queries.len() / d;
        let mut out = vec![usize::MAX; nq];
        index.search_block_body(pulp::Scalar::new(), &queries, &mut out);
        check("scalar", &out);
        // The kernel under one instruction set's token (each token type has its own `vectorize`).
        macro_rules! on_isa {
            ($token:expr, $name:literal) => {
                if let Some(simd) = $token {
                    let mut out = vec![usize::MAX; nq];
                    let block = SearchBlock {
                        index: &index,
                        queries: &queries,
                        out: &mut out,
                    };
                    simd.vectorize(|| pulp::WithSimd::with_simd(block, simd));
                    check($name, &out);
                }
            };
        }
        #[cfg(target_arch = "x86_64")]
        {
            on_isa!(pulp::x86::V3::try_new(), "avx2");
            on_isa!(pulp::x86::V4::try_new(), "avx512");
        }
        // The dispatching entry point and the threaded search agree with the kernel.
        assert_eq!(index.search(&queries), {
            let mut o = vec![0; nq];
            index.search_block(&queries, &mut o);
            o
        });
    }
}
