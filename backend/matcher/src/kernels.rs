//! f32 kernels on row-major slices: the backbone's CPU path.
//!
//! Why not candle's tensor operations on the CPU: its element-wise operations (GELU, RoPE's products,
//! residual adds) run on one thread and allocate a fresh tensor each, its softmax calls the scalar
//! `exp`, and attention needs strided copies to put heads side by side. At the released size those
//! cost as much as the matrix products themselves. Here matrix products go straight to `gemm` on
//! strided views (bias and residual folded into the destination), and the element-wise work runs in
//! place, in parallel, vectorised at run time through `pulp` (AVX-512 / AVX2 where present).
//!
//! Everything is `f32` with the same operation order as the candle path, except `exp` and `erf`, which
//! are polynomial approximations (`exp` within 2 ulp, `erf` within 4e-7 relative; tested below).

use mnav_core::simd::SimdPath;
use pulp::{Simd, WithSimd};
use rayon::prelude::*;

use candle_core::{Storage, Tensor};

use crate::weights::{MatcherError, Result};

/// Runs `f` on the floats of a contiguous f32 CPU tensor (weights), without copying them.
pub(crate) fn with_floats<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let (storage, layout) = t.storage_and_layout();
    let Storage::Cpu(cpu) = &*storage else {
        return Err(MatcherError::Config("CPU kernels need CPU tensors".into()));
    };
    if !layout.is_contiguous() {
        return Err(MatcherError::Config("CPU kernels need contiguous weights".into()));
    }
    let data = cpu.as_slice::<f32>()?;
    let floats = data
        .get(layout.start_offset()..layout.start_offset() + t.elem_count())
        .ok_or_else(|| MatcherError::Config("tensor storage shorter than its layout".into()))?;
    f(floats)
}

/// A read-only strided matrix view: element `(i, j)` is `data[i·row_stride + j·col_stride]`.
#[derive(Debug, Clone, Copy)]
pub struct MatRef<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    row_stride: usize,
    col_stride: usize,
}

/// Index one past the last element a `rows × cols` view with these strides touches.
fn extent(rows: usize, cols: usize, row_stride: usize, col_stride: usize) -> usize {
    if rows == 0 || cols == 0 {
        0
    } else {
        (rows - 1) * row_stride + (cols - 1) * col_stride + 1
    }
}

fn check_extent(len: usize, rows: usize, cols: usize, rs: usize, cs: usize) -> Result<()> {
    let need = extent(rows, cols, rs, cs);
    if need > len {
        return Err(MatcherError::Config(format!(
            "matrix view {rows}x{cols} (strides {rs}, {cs}) needs {need} floats, the buffer has {len}"
        )));
    }
    Ok(())
}

impl<'a> MatRef<'a> {
    /// A strided view; fails if it would read past the end of `data`.
    pub fn new(
        data: &'a [f32],
        rows: usize,
        cols: usize,
        row_stride: usize,
        col_stride: usize,
    ) -> Result<Self> {
        check_extent(data.len(), rows, cols, row_stride, col_stride)?;
        Ok(Self {
            data,
            rows,
            cols,
            row_stride,
            col_stride,
        })
    }

    /// A dense row-major `rows × cols` view of the start of `data`.
    pub fn row_major(data: &'a [f32], rows: usize, cols: usize) -> Result<Self> {
        Self::new(data, rows, cols, cols, 1)
    }

    /// The transpose (no copy).
    pub fn t(self) -> Self {
        Self {
            rows: self.cols,
            cols: self.rows,
            row_stride: self.col_stride,
            col_stride: self.row_stride,
            ..self
        }
    }
}

/// A writable strided view.
#[derive(Debug)]
pub struct MatMut<'a> {
    data: &'a mut [f32],
    rows: usize,
    cols: usize,
    row_stride: usize,
}

impl<'a> MatMut<'a> {
    /// A view with row stride `row_stride` and unit column stride; fails if it would write past
    /// the end of `data`.
    pub fn new(data: &'a mut [f32], rows: usize, cols: usize, row_stride: usize) -> Result<Self> {
        check_extent(data.len(), rows, cols, row_stride, 1)?;
        if cols > row_stride && rows > 1 {
            return Err(MatcherError::Config(format!(
                "rows of {cols} floats overlap at row stride {row_stride}"
            )));
        }
        Ok(Self {
            data,
            rows,
            cols,
            row_stride,
        })
    }

    /// A dense row-major `rows × cols` view of the start of `data`.
    pub fn row_major(data: &'a mut [f32], rows: usize, cols: usize) -> Result<Self> {
        Self::new(data, rows, cols, cols)
    }
}

/// How many threads a matrix product may use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Threads {
    /// The calling thread only (inside an already parallel loop).
    One,
    /// Rayon's pool.
    All,
}

/// `dst ← a·b` (or `dst ← dst + a·b` with `accumulate`), on the instruction set `MNAV_SIMD` allows
/// ([`SimdPath::current`]).
pub fn matmul(
    dst: MatMut<'_>,
    a: MatRef<'_>,
    b: MatRef<'_>,
    accumulate: bool,
    threads: Threads,
) -> Result<()> {
    matmul_on(SimdPath::current(), dst, a, b, accumulate, threads)
}

/// [`matmul`] with gemm's kernels for `path`.
fn matmul_on(
    path: SimdPath,
    dst: MatMut<'_>,
    a: MatRef<'_>,
    b: MatRef<'_>,
    accumulate: bool,
    threads: Threads,
) -> Result<()> {
    if a.rows != dst.rows || b.cols != dst.cols || a.cols != b.rows {
        return Err(MatcherError::Config(format!(
            "matrix product of {}x{} and {}x{} into {}x{}",
            a.rows, a.cols, b.rows, b.cols, dst.rows, dst.cols
        )));
    }
    let (m, n, k) = (dst.rows, dst.cols, a.cols);
    if m == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        if !accumulate {
            for row in dst.data.chunks_mut(dst.row_stride.max(1)).take(m) {
                row[..n].fill(0.0);
            }
        }
        return Ok(());
    }
    let parallelism = match threads {
        Threads::One => gemm_common::Parallelism::None,
        Threads::All => gemm_common::Parallelism::Rayon(0),
    };
    let isize_of =
        |v: usize| isize::try_from(v).map_err(|_| MatcherError::Config(format!("stride {v} too large")));
    let (dst_rs, a_rs, a_cs, b_rs, b_cs) = (
        isize_of(dst.row_stride)?,
        isize_of(a.row_stride)?,
        isize_of(a.col_stride)?,
        isize_of(b.row_stride)?,
        isize_of(b.col_stride)?,
    );
    // SAFETY: the constructors of `MatRef` / `MatMut` checked that every element the product reads
    // (`a`, `b`) or writes (`dst`) lies inside its slice, the shapes agree (checked above), `dst`
    // is borrowed exclusively and its rows do not overlap, so `gemm` stays in bounds and writes
    // memory nothing else reads.
    #[allow(unsafe_code)]
    unsafe {
        gemm_on(
            path,
            Product {
                m,
                n,
                k,
                dst: dst.data.as_mut_ptr(),
                dst_rs,
                accumulate,
                lhs: a.data.as_ptr(),
                lhs_cs: a_cs,
                lhs_rs: a_rs,
                rhs: b.data.as_ptr(),
                rhs_cs: b_cs,
                rhs_rs: b_rs,
                parallelism,
            },
        );
    }
    Ok(())
}

/// One call's operands for [`gemm_on`] (columns of `dst` are contiguous).
struct Product {
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    dst_rs: isize,
    accumulate: bool,
    lhs: *const f32,
    lhs_cs: isize,
    lhs_rs: isize,
    rhs: *const f32,
    rhs_cs: isize,
    rhs_rs: isize,
    parallelism: gemm_common::Parallelism,
}

/// gemm's f32 product with its kernels for `path`. `gemm::gemm` takes the widest kernels the CPU
/// has, whatever `MNAV_SIMD` says; a narrower path goes through gemm's generic driver with that
/// instruction set's kernels, as gemm's own dispatch would call them on a CPU without more.
///
/// # Safety
/// As `gemm::gemm`: every element the strides reach lies inside live buffers, `dst` is written by
/// nothing else and its elements do not overlap.
#[allow(unsafe_code)]
unsafe fn gemm_on(path: SimdPath, p: Product) {
    use gemm_common::simd::MixedSimd;
    /// `$f(pre…, the product's operands…, post…)`: gemm's entry points take the operands in the
    /// same order, `dst ← 1·dst + 1·lhs·rhs`, nothing conjugated.
    macro_rules! call {
        ($f:expr, [$($pre:expr),*], [$($post:expr),*]) => {
            $f(
                $($pre,)*
                p.m, p.n, p.k,
                p.dst, 1, p.dst_rs, p.accumulate,
                p.lhs, p.lhs_cs, p.lhs_rs,
                p.rhs, p.rhs_cs, p.rhs_rs,
                1.0, 1.0,
                false, false, false,
                $($post),*
            )
        };
    }
    /// gemm's generic driver with one kernel set (`$kernels`, `$simd`, `$lanes` f32 per vector).
    macro_rules! generic {
        ($simd:ty, $kernels:path, $lanes:expr) => {{
            use $kernels as kernels;
            match <$simd as MixedSimd<f32, f32, f32, f32>>::try_new() {
                // SAFETY: the caller's contract, which is gemm's.
                Some(simd) => unsafe {
                    call!(
                        gemm_common::gemm::gemm_basic_generic::<
                            _,
                            f32,
                            { $lanes },
                            { kernels::MR_DIV_N * $lanes },
                            { kernels::NR },
                            { kernels::MR_DIV_N },
                            { kernels::H_M },
                            { kernels::H_N },
                        >,
                        [simd],
                        [
                            |a, b, c| a * b + c,
                            &kernels::UKR,
                            &kernels::H_UKR,
                            false,
                            p.parallelism
                        ]
                    )
                },
                // `SimdPath::current` never names a path the CPU lacks.
                None => unsafe { call!(gemm::gemm, [], [p.parallelism]) },
            }
        }};
    }
    if path == SimdPath::best() {
        // gemm's own dispatch: the widest kernels this CPU has.
        // SAFETY: the caller's contract, which is gemm's.
        return unsafe { call!(gemm::gemm, [], [p.parallelism]) };
    }
    #[cfg(target_arch = "x86_64")]
    match path {
        SimdPath::Scalar => generic!(gemm_common::simd::Scalar, gemm_f32::microkernel::scalar::f32, 1),
        SimdPath::Avx2 => generic!(gemm_common::simd::V3, gemm_f32::microkernel::fma::f32, 8),
        // SAFETY: the caller's contract, which is gemm's.
        SimdPath::Avx512 => unsafe { call!(gemm::gemm, [], [p.parallelism]) },
    }
    // SAFETY: the caller's contract, which is gemm's.
    #[cfg(not(target_arch = "x86_64"))]
    unsafe {
        call!(gemm::gemm, [], [p.parallelism])
    }
}

/// `x[r, :] ← x[r, :] + bias` for every row of a row-major `[rows, bias.len()]` buffer.
pub fn add_bias_rows(x: &mut [f32], bias: &[f32]) {
    let c = bias.len();
    if c == 0 {
        return;
    }
    x.par_chunks_mut(c).for_each(|row| {
        for (v, b) in row.iter_mut().zip(bias) {
            *v += b;
        }
    });
}

/// Rows per parallel task for element-wise work (large enough to amortise the scheduling).
fn rows_per_task(cols: usize) -> usize {
    (16_384 / cols.max(1)).max(1)
}

/// Layer norm of each row of a row-major `[rows, w.len()]` buffer into `out` (same shape):
/// `(x − mean) / sqrt(var + eps) · w + b`, biased variance, as PyTorch.
pub fn layer_norm(x: &[f32], w: &[f32], b: &[f32], eps: f32, out: &mut [f32]) -> Result<()> {
    let c = w.len();
    if c == 0 || b.len() != c || !x.len().is_multiple_of(c) || out.len() != x.len() {
        return Err(MatcherError::Config(format!(
            "layer norm of {} floats with {} weights, {} biases into {} floats",
            x.len(),
            c,
            b.len(),
            out.len()
        )));
    }
    let per = rows_per_task(c) * c;
    out.par_chunks_mut(per)
        .zip(x.par_chunks(per))
        .for_each(|(out, x)| widest(LayerNormRows { x, w, b, eps, out }));
    Ok(())
}

/// Runs a kernel body compiled for the widest instruction set this CPU has (AVX-512 or AVX2,
/// through `pulp`; capped by `MNAV_SIMD`, [`mnav_core::simd::SimdPath::current`]), so that its
/// plain loops vectorise; the crate itself is built for baseline
/// x86-64. Bodies are `WithSimd` types, generic over the instruction set, because a closure would be
/// compiled once, for the baseline (seen in the disassembly: SSE code in the softmax).
#[inline(always)]
pub(crate) fn widest<Op: WithSimd>(op: Op) -> Op::Output {
    mnav_core::simd::SimdPath::current().dispatch(op)
}

struct LayerNormRows<'a> {
    x: &'a [f32],
    w: &'a [f32],
    b: &'a [f32],
    eps: f32,
    out: &'a mut [f32],
}

impl WithSimd for LayerNormRows<'_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, _simd: S) {
        let c = self.w.len();
        for (o, r) in self.out.chunks_exact_mut(c).zip(self.x.chunks_exact(c)) {
            let mean = sum_lanes(r, |v| v) / c as f32;
            let var = sum_lanes(r, |v| (v - mean) * (v - mean)) / c as f32;
            let inv = 1.0 / (var + self.eps).sqrt();
            for (((o, v), w), b) in o.iter_mut().zip(r).zip(self.w).zip(self.b) {
                *o = (v - mean) * inv * w + b;
            }
        }
    }
}

/// `Σ f(v)` over `values` with 16 independent partial sums, block by block, so that the compiler
/// keeps them in one vector register (an index-modulo accumulator does not vectorise).
#[inline(always)]
fn sum_lanes(values: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0f32; 16];
    let mut blocks = values.chunks_exact(16);
    for block in &mut blocks {
        for (a, &v) in acc.iter_mut().zip(block) {
            *a += f(v);
        }
    }
    let tail: f32 = blocks.remainder().iter().map(|&v| f(v)).sum();
    acc.iter().sum::<f32>() + tail
}

/// GELU with the exact (erf) form, in place: `x · (1 + erf(x/√2)) / 2`.
pub fn gelu_erf_in_place(x: &mut [f32]) {
    x.par_chunks_mut(16_384).for_each(|chunk| widest(Gelu(chunk)));
}

struct Gelu<'a>(&'a mut [f32]);

impl WithSimd for Gelu<'_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, _simd: S) {
        for v in self.0.iter_mut() {
            *v = 0.5 * *v * (1.0 + erf(*v * std::f32::consts::FRAC_1_SQRT_2));
        }
    }
}

/// Row-wise softmax in place over a row-major buffer with rows of `cols` floats.
pub fn softmax_rows_in_place(x: &mut [f32], cols: usize) {
    if cols == 0 {
        return;
    }
    widest(SoftmaxRows { x, cols })
}

struct SoftmaxRows<'a> {
    x: &'a mut [f32],
    cols: usize,
}

impl WithSimd for SoftmaxRows<'_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, _simd: S) {
        for row in self.x.chunks_exact_mut(self.cols) {
            let mut lanes = [f32::NEG_INFINITY; 16];
            let mut blocks = row.chunks_exact(16);
            for block in &mut blocks {
                for (m, &v) in lanes.iter_mut().zip(block) {
                    *m = if v > *m { v } else { *m };
                }
            }
            let mut max = lanes.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
            for &v in blocks.remainder() {
                max = max.max(v);
            }
            for v in row.iter_mut() {
                *v = exp(*v - max);
            }
            let inv = 1.0 / sum_lanes(row, |v| v);
            for v in row.iter_mut() {
                *v *= inv;
            }
        }
    }
}

/// `e^x` for f32 (Cephes' `expf`: range reduction by ln 2 in two parts, degree-6 polynomial),
/// written branch-free so that loops over it vectorise. Inputs below about −87.7 give 0 (no
/// subnormal results) and inputs above 88 give `e^88`: softmax only feeds it values ≤ 0.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let x = x.clamp(-88.0, 88.0);
    let n = (x * LOG2E + 0.5).floor();
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let y = p * r * r + r + 1.0;
    // 2^n through the exponent field, without a float-to-int conversion (Rust's saturating `as`
    // does not vectorise): adding 1.5·2^23 puts the integer n + 127 (0..=254 after the clamp) in
    // the low mantissa bits, and the shift moves it into the exponent field (0 gives +0.0).
    let biased = (n + (12_582_912.0 + 127.0)).to_bits() << 23;
    y * f32::from_bits(biased)
}

/// `erf(x)` for f32 (a rational minimax approximation on [−4, 4], ±1 outside), branch-free.
#[inline(always)]
pub fn erf(x: f32) -> f32 {
    let x = x.clamp(-4.0, 4.0);
    let x2 = x * x;
    let mut p = -2.726_142_3e-10_f32;
    p = p * x2 + 2.770_681_4e-8;
    p = p * x2 + -2.101_024_1e-6;
    p = p * x2 + -5.692_506_4e-5;
    p = p * x2 + -7.349_906_3e-4;
    p = p * x2 + -2.954_6e-3;
    p = p * x2 + -1.609_603_3e-2;
    let p = p * x;
    let mut q = -1.456_607_2e-5_f32;
    q = q * x2 + -2.133_740_6e-4;
    q = q * x2 + -1.682_827e-3;
    q = q * x2 + -7.373_329_4e-3;
    q = q * x2 + -1.426_474e-2;
    p / q
}

/// Applies RoPE2D in place to heads laid out in rows: for each row `r` (token `r % tokens`) and head
/// `h`, the `head_dim` floats at `r·row_stride + offset + h·head_dim` are rotated with row `r % tokens`
/// of `cos` / `sin` (`[tokens, head_dim]`) and then multiplied by `scale`. The rotation is
/// `v·cos + rotate_half(v)·sin` per half of the head, as [`crate::Rope2d::apply`].
#[allow(clippy::too_many_arguments)]
pub fn rope_in_place(
    buf: &mut [f32],
    row_stride: usize,
    offset: usize,
    heads: usize,
    head_dim: usize,
    tokens: usize,
    cos: &[f32],
    sin: &[f32],
    scale: f32,
) -> Result<()> {
    let d = head_dim;
    if d == 0 || !d.is_multiple_of(4) || tokens == 0 || cos.len() != tokens * d || sin.len() != cos.len() {
        return Err(MatcherError::Config(format!(
            "RoPE2D of head dim {d} over {tokens} tokens with tables of {} floats",
            cos.len()
        )));
    }
    if row_stride == 0 || !buf.len().is_multiple_of(row_stride) || offset + heads * d > row_stride {
        return Err(MatcherError::Config(format!(
            "RoPE2D rows of stride {row_stride}, heads at {offset}..{}, buffer of {} floats",
            offset + heads * d,
            buf.len()
        )));
    }
    let per_task = rows_per_task(row_stride);
    buf.par_chunks_mut(row_stride * per_task)
        .enumerate()
        .for_each(|(task, rows)| {
            widest(RopeRows {
                rows,
                first: task * per_task,
                row_stride,
                offset,
                heads,
                d,
                tokens,
                cos,
                sin,
                scale,
            })
        });
    Ok(())
}

struct RopeRows<'a> {
    rows: &'a mut [f32],
    /// Index of the first row within the whole buffer.
    first: usize,
    row_stride: usize,
    offset: usize,
    heads: usize,
    d: usize,
    tokens: usize,
    cos: &'a [f32],
    sin: &'a [f32],
    scale: f32,
}

impl WithSimd for RopeRows<'_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, _simd: S) {
        let (d, q, scale) = (self.d, self.d / 4, self.scale);
        for (i, row) in self.rows.chunks_exact_mut(self.row_stride).enumerate() {
            let t = (self.first + i) % self.tokens;
            let (c, s) = (&self.cos[t * d..][..d], &self.sin[t * d..][..d]);
            for head in row[self.offset..self.offset + self.heads * d].chunks_exact_mut(d) {
                for half in 0..2 {
                    let o = half * 2 * q;
                    let (a, b) = head[o..o + 2 * q].split_at_mut(q);
                    let (ca, cb) = (&c[o..o + q], &c[o + q..o + 2 * q]);
                    let (sa, sb) = (&s[o..o + q], &s[o + q..o + 2 * q]);
                    for j in 0..q {
                        let (x0, x1) = (a[j], b[j]);
                        a[j] = (x0 * ca[j] + (-x1) * sa[j]) * scale;
                        b[j] = (x1 * cb[j] + x0 * sb[j]) * scale;
                    }
                }
            }
        }
    }
}

/// Where one operand of [`attention`] lives: heads side by side in rows of a row-major buffer,
/// head `h` of token `n` of batch item `b` at `(b·tokens + n)·row_stride + offset + h·head_dim`.
#[derive(Debug, Clone, Copy)]
pub struct HeadsIn<'a> {
    /// The buffer.
    pub data: &'a [f32],
    /// Floats per token row.
    pub row_stride: usize,
    /// Start of head 0 within a row.
    pub offset: usize,
    /// Tokens per batch item.
    pub tokens: usize,
}

impl<'a> HeadsIn<'a> {
    fn head(&self, batch: usize, head: usize, head_dim: usize) -> Result<MatRef<'a>> {
        let start = batch * self.tokens * self.row_stride + self.offset + head * head_dim;
        let data = self.data.get(start..).ok_or_else(|| {
            MatcherError::Config(format!(
                "head {head} of batch item {batch} starts past the buffer"
            ))
        })?;
        MatRef::new(data, self.tokens, head_dim, self.row_stride, 1)
    }
}

/// Multi-head attention `softmax(q·kᵀ)·v` (q already scaled) for `batch` items and `heads` heads of
/// `head_dim`; the result is row-major `[batch · q.tokens, heads · head_dim]`. Heads run in parallel,
/// each on one thread.
pub fn attention(
    q: HeadsIn<'_>,
    k: HeadsIn<'_>,
    v: HeadsIn<'_>,
    batch: usize,
    heads: usize,
    head_dim: usize,
) -> Result<Vec<f32>> {
    let (nq, nk, d) = (q.tokens, k.tokens, head_dim);
    if v.tokens != nk {
        return Err(MatcherError::Config(format!(
            "attention keys have {nk} tokens, values {}",
            v.tokens
        )));
    }
    // Each task's [nq, d] result, in (batch, head) order.
    let mut per_head = vec![0f32; batch * heads * nq * d];
    per_head
        .par_chunks_mut((nq * d).max(1))
        .enumerate()
        .try_for_each_init(Vec::new, |logits: &mut Vec<f32>, (task, out)| -> Result<()> {
            let (bi, h) = (task / heads, task % heads);
            logits.resize(nq * nk, 0.0);
            let (qh, kh, vh) = (q.head(bi, h, d)?, k.head(bi, h, d)?, v.head(bi, h, d)?);
            matmul(
                MatMut::row_major(logits, nq, nk)?,
                qh,
                kh.t(),
                false,
                Threads::One,
            )?;
            softmax_rows_in_place(logits, nk);
            matmul(
                MatMut::row_major(out, nq, d)?,
                MatRef::row_major(logits, nq, nk)?,
                vh,
                false,
                Threads::One,
            )
        })?;
    let c = heads * d;
    let mut merged = vec![0f32; batch * nq * c];
    merged
        .par_chunks_mut(c.max(1))
        .enumerate()
        .for_each(|(row, dst)| {
            let (bi, n) = (row / nq.max(1), row % nq.max(1));
            for (h, dst) in dst.chunks_exact_mut(d).enumerate() {
                let src = ((bi * heads + h) * nq + n) * d;
                dst.copy_from_slice(&per_head[src..src + d]);
            }
        });
    Ok(merged)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ulps(a: f32, b: f32) -> u32 {
        (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs() as u32
    }

    #[test]
    fn exp_is_within_two_ulp_over_the_softmax_range() {
        let mut worst = 0;
        let mut x = -87.0f32;
        while x <= 88.0 {
            let want = (x as f64).exp() as f32;
            worst = worst.max(ulps(exp(x), want));
            x += 0.000_731;
        }
        assert!(worst <= 2, "worst error {worst} ulp");
        assert_eq!(exp(0.0), 1.0);
        assert_eq!(exp(-200.0), 0.0);
        assert!(exp(f32::NEG_INFINITY) == 0.0);
    }

    #[test]
    fn erf_is_close_to_the_f64_reference() {
        let mut worst_rel = 0f64;
        let mut x = -6.0f32;
        while x <= 6.0 {
            let want = libm::erf(x as f64);
            let err = (erf(x) as f64 - want).abs();
            worst_rel = worst_rel.max(err / want.abs().max(1e-3));
            x += 0.000_37;
        }
        assert!(worst_rel < 4e-7, "worst relative error {worst_rel:e}");
        assert_eq!(erf(0.0), 0.0);
        // Beyond the clamp the approximation holds its value at ±4: one ulp below 1.
        assert!((erf(10.0) - 1.0).abs() <= f32::EPSILON);
        assert_eq!(erf(-10.0), -erf(10.0));
    }

    /// Deterministic values in [-1, 1).
    fn values(n: usize, seed: u32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                (s as f32 / u32::MAX as f32) * 2.0 - 1.0
            })
            .collect()
    }

    #[test]
    fn strided_matmul_matches_the_naive_product() {
        let (m, n, k) = (37, 29, 53);
        let a = values(m * k * 2, 1); // a is every other column of a [m, 2k] buffer
        let b = values(n * k, 2); // b is stored transposed: [n, k]
        let mut dst = values(m * (n + 3), 3);
        let before = dst.clone();
        let av = MatRef::new(&a, m, k, 2 * k, 2).expect("a view");
        let bv = MatRef::row_major(&b, n, k).expect("b view").t();
        // gemm's kernels of every instruction set this CPU has, as `MNAV_SIMD` picks them.
        for path in SimdPath::available() {
            for threads in [Threads::One, Threads::All] {
                dst.copy_from_slice(&before);
                matmul_on(
                    path,
                    MatMut::new(&mut dst, m, n, n + 3).expect("dst"),
                    av,
                    bv,
                    true,
                    threads,
                )
                .expect("product");
                for i in 0..m {
                    for j in 0..n + 3 {
                        let want = if j < n {
                            before[i * (n + 3) + j]
                                + (0..k).map(|p| a[i * 2 * k + 2 * p] * b[j * k + p]).sum::<f32>()
                        } else {
                            before[i * (n + 3) + j]
                        };
                        assert!((dst[i * (n + 3) + j] - want).abs() < 1e-4, "{path:?} ({i}, {j})");
                    }
                }
            }
        }
    }

    #[test]
    fn views_past_the_buffer_are_refused() {
        let data = vec![0f32; 10];
        assert!(MatRef::new(&data, 3, 4, 4, 1).is_err());
        assert!(MatRef::new(&data, 2, 5, 5, 1).is_ok());
        let mut out = vec![0f32; 10];
        assert!(MatMut::new(&mut out, 2, 6, 5).is_err());
        let a = MatRef::row_major(&data, 2, 5).expect("a");
        let mut dst = vec![0f32; 4];
        let err = matmul(
            MatMut::row_major(&mut dst, 2, 2).expect("dst"),
            a,
            a,
            false,
            Threads::One,
        );
        assert!(err.is_err());
    }

    #[test]
    fn softmax_rows_sum_to_one_and_match_the_f64_reference() {
        let cols = 77;
        let mut x: Vec<f32> = values(cols * 5, 4).iter().map(|v| v * 30.0).collect();
        let orig = x.clone();
        softmax_rows_in_place(&mut x, cols);
        for (row, orig) in x.chunks(cols).zip(orig.chunks(cols)) {
            let max = orig.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b as f64));
            let sum: f64 = orig.iter().map(|&v| (v as f64 - max).exp()).sum();
            for (&p, &v) in row.iter().zip(orig) {
                let want = (v as f64 - max).exp() / sum;
                assert!((p as f64 - want).abs() <= 1e-6 * want.max(1e-3), "{p} vs {want}");
            }
        }
    }

    #[test]
    fn layer_norm_and_gelu_match_the_f64_reference() {
        let c = 45;
        let x = values(c * 7, 5);
        let w = values(c, 6);
        let b = values(c, 7);
        let mut out = vec![0f32; x.len()];
        layer_norm(&x, &w, &b, 1e-6, &mut out).expect("layer norm");
        for (o, r) in out.chunks(c).zip(x.chunks(c)) {
            let mean = r.iter().map(|&v| v as f64).sum::<f64>() / c as f64;
            let var = r.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / c as f64;
            for j in 0..c {
                let want = (r[j] as f64 - mean) / (var + 1e-6).sqrt() * w[j] as f64 + b[j] as f64;
                assert!((o[j] as f64 - want).abs() < 2e-6, "{} vs {want}", o[j]);
            }
        }
        let mut g: Vec<f32> = x.iter().map(|v| v * 5.0).collect();
        let orig = g.clone();
        gelu_erf_in_place(&mut g);
        for (&y, &v) in g.iter().zip(&orig) {
            let want = 0.5 * v as f64 * (1.0 + libm::erf(v as f64 / std::f64::consts::SQRT_2));
            assert!((y as f64 - want).abs() < 2e-6, "gelu({v}) = {y}, want {want}");
        }
        assert!(layer_norm(&x, &w, &b[..3], 1e-6, &mut out).is_err());
    }

    #[test]
    fn attention_matches_the_naive_computation() {
        let (batch, heads, d, nq, nk) = (2, 3, 8, 5, 7);
        let c = heads * d;
        // q in a [batch·nq, 3c] buffer at offset c (like the middle of a qkv row), k and v side by
        // side in a [batch·nk, 2c] buffer.
        let qbuf = values(batch * nq * 3 * c, 8);
        let kvbuf = values(batch * nk * 2 * c, 9);
        let q = HeadsIn {
            data: &qbuf,
            row_stride: 3 * c,
            offset: c,
            tokens: nq,
        };
        let k = HeadsIn {
            data: &kvbuf,
            row_stride: 2 * c,
            offset: 0,
            tokens: nk,
        };
        let v = HeadsIn {
            data: &kvbuf,
            row_stride: 2 * c,
            offset: c,
            tokens: nk,
        };
        let out = attention(q, k, v, batch, heads, d).expect("attention");
        for bi in 0..batch {
            for h in 0..heads {
                for i in 0..nq {
                    let qi = &qbuf[(bi * nq + i) * 3 * c + c + h * d..][..d];
                    let logits: Vec<f64> = (0..nk)
                        .map(|j| {
                            let kj = &kvbuf[(bi * nk + j) * 2 * c + h * d..][..d];
                            qi.iter().zip(kj).map(|(a, b)| (a * b) as f64).sum()
                        })
                        .collect();
                    let max = logits.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b));
                    let sum: f64 = logits.iter().map(|l| (l - max).exp()).sum();
                    for e in 0..d {
                        let want: f64 = (0..nk)
                            .map(|j| {
                                (logits[j] - max).exp() / sum
                                    * kvbuf[(bi * nk + j) * 2 * c + c + h * d + e] as f64
                            })
                            .sum();
                        let got = out[(bi * nq + i) * c + h * d + e] as f64;
                        assert!(
                            (got - want).abs() < 1e-5,
                            "({bi}, {h}, {i}, {e}): {got} vs {want}"
                        );
                    }
                }
            }
        }
    }
}
