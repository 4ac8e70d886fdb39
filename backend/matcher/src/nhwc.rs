//! Channels-last (`[H, W, C]`) convolutions and resampling for the DPT head.
//!
//! Why not candle's `conv2d`: on this CPU its NCHW convolutions (scalar im2col gathers per tile) run at
//! about 45 GFLOP/s while its matrix product runs at about 300. With channels last, every im2col entry
//! is a contiguous run of `C` floats, so the patch matrix of a band of output rows is a few memcpys
//! and the convolution is one large matrix product per band. Weights are read in the official layouts
//! (`[C_out, C_in, kh, kw]`, and `[C_in, C_out, k, k]` for the transposed convolution) and rearranged
//! once at load time.
//!
//! Non-CPU tensors take candle's own convolution (the layout is converted around it).

use candle_core::{Device, Storage, Tensor};
use candle_nn::{Conv2d, ConvTranspose2d, Module};
use rayon::prelude::*;

use crate::kernels::{MatMut, MatRef, Threads, matmul, with_floats};
use crate::weights::{MatcherError, Result};

/// Floats of patch matrix per band: large enough for an efficient matrix product, small enough
/// to stay out of the way (24 MiB).
const BAND_FLOATS: usize = 6 << 20;

/// A square 2-D convolution on `[H, W, C_in]` tensors (symmetric zero padding, no dilation).
#[derive(Debug, Clone)]
pub struct Conv2dNhwc {
    /// `[k·k·C_in, C_out]`, rows ordered (ky, kx, c_in) like the patch matrix.
    weight: Tensor,
    bias: Option<Tensor>,
    /// The official module, for devices other than the CPU.
    nchw: Conv2d,
    k: usize,
    stride: usize,
    padding: usize,
    c_in: usize,
    c_out: usize,
}

impl Conv2dNhwc {
    /// Rearranges a loaded candle convolution (dilation 1, one group).
    pub fn new(conv: Conv2d) -> candle_core::Result<Self> {
        let cfg = *conv.config();
        let (c_out, c_in, kh, kw) = conv.weight().dims4()?;
        if kh != kw || cfg.dilation != 1 || cfg.groups != 1 {
            candle_core::bail!("channels-last conv supports square kernels, dilation 1, one group");
        }
        let weight = conv
            .weight()
            .permute((2, 3, 1, 0))?
            .reshape((kh * kw * c_in, c_out))?
            .contiguous()?;
        Ok(Self {
            weight,
            bias: conv.bias().cloned(),
            k: kh,
            stride: cfg.stride,
            padding: cfg.padding,
            c_in,
            c_out,
            nchw: conv,
        })
    }

    /// Output size for an input of `h × w`.
    fn out_hw(&self, h: usize, w: usize) -> candle_core::Result<(usize, usize)> {
        let (ph, pw) = (h + 2 * self.padding, w + 2 * self.padding);
        if ph < self.k || pw < self.k {
            candle_core::bail!("input {h}x{w} smaller than the {}x{} kernel", self.k, self.k);
        }
        Ok(((ph - self.k) / self.stride + 1, (pw - self.k) / self.stride + 1))
    }

    /// `[H, W, C_in]` → `[H_out, W_out, C_out]`.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.forward_then(x, |y| Ok(y.clone()))
    }

    /// `then(conv(x))`, with `then` applied to each band of output rows (`[pixels, C_out]`, bias
    /// added) before the bands are joined, so that a pixel-wise tail (ReLU, 1x1 convolution) never
    /// materialises the full-width output. `then` must keep the pixel count.
    pub fn forward_then(
        &self,
        x: &Tensor,
        then: impl Fn(&Tensor) -> candle_core::Result<Tensor>,
    ) -> candle_core::Result<Tensor> {
        let (h, w, c) = x.dims3()?;
        if c != self.c_in {
            candle_core::bail!("conv expects {} channels, got {c}", self.c_in);
        }
        let (ho, wo) = self.out_hw(h, w)?;
        let with_bias = |y: Tensor| match &self.bias {
            Some(b) => then(&y.broadcast_add(b)?),
            None => then(&y),
        };
        let bands = if !matches!(x.device(), Device::Cpu) {
            let y = self
                .nchw
                .forward(&x.permute((2, 0, 1))?.unsqueeze(0)?.contiguous()?)?;
            vec![then(
                &y.squeeze(0)?.permute((1, 2, 0))?.reshape((ho * wo, self.c_out))?,
            )?]
        } else if self.k == 1 && self.stride == 1 && self.padding == 0 {
            vec![with_bias(x.reshape((h * w, c))?.matmul(&self.weight)?)?]
        } else {
            let x = x.contiguous()?;
            let (storage, layout) = x.storage_and_layout();
            let Storage::Cpu(cpu) = &*storage else {
                candle_core::bail!("expected a CPU tensor");
            };
            let data = &cpu.as_slice::<f32>()?[layout.start_offset()..][..h * w * c];
            let kk = self.k * self.k * c;
            let rows_per_band = (BAND_FLOATS / (wo * kk).max(1)).clamp(1, ho);
            let mut bands = Vec::with_capacity(ho.div_ceil(rows_per_band));
            for y0 in (0..ho).step_by(rows_per_band) {
                let y1 = (y0 + rows_per_band).min(ho);
                let col = self.patch_matrix(data, (h, w), (y0, y1), wo);
                let col = Tensor::from_vec(col, ((y1 - y0) * wo, kk), x.device())?;
                bands.push(with_bias(col.matmul(&self.weight)?)?);
            }
            bands
        };
        let y = Tensor::cat(&bands, 0)?;
        let (pixels, channels) = y.dims2()?;
        if pixels != ho * wo {
            candle_core::bail!("the band tail changed the pixel count");
        }
        y.reshape((ho, wo, channels))
    }

    /// The patch matrix of output rows `y0..y1`: one row of `k·k·C_in` per output pixel, zero
    /// where the kernel hangs over the border.
    fn patch_matrix(
        &self,
        data: &[f32],
        (h, w): (usize, usize),
        (y0, y1): (usize, usize),
        wo: usize,
    ) -> Vec<f32> {
        let (k, c, s, p) = (self.k, self.c_in, self.stride, self.padding);
        let kk = k * k * c;
        let mut col = vec![0f32; (y1 - y0) * wo * kk];
        col.par_chunks_mut(wo * kk).enumerate().for_each(|(r, out_row)| {
            let oy = y0 + r;
            for (ox, patch) in out_row.chunks_exact_mut(kk).enumerate() {
                for ky in 0..k {
                    let Some(iy) = (oy * s + ky).checked_sub(p).filter(|&iy| iy < h) else {
                        continue;
                    };
                    for kx in 0..k {
                        let Some(ix) = (ox * s + kx).checked_sub(p).filter(|&ix| ix < w) else {
                            continue;
                        };
                        let src = (iy * w + ix) * c;
                        patch[(ky * k + kx) * c..][..c].copy_from_slice(&data[src..src + c]);
                    }
                }
            }
        });
        col
    }
}

/// A transposed convolution whose stride equals its kernel size and without padding (the DPT's
/// `act_postprocess` upsamplers): the output blocks do not overlap, so it is one matrix product.
#[derive(Debug, Clone)]
pub struct PatchUpsampleNhwc {
    /// `[C_in, k·k·C_out]`, columns ordered (ky, kx, c_out).
    weight: Tensor,
    bias: Option<Tensor>,
    k: usize,
    c_in: usize,
    c_out: usize,
}

impl PatchUpsampleNhwc {
    /// Rearranges a loaded candle transposed convolution.
    pub fn new(conv: &ConvTranspose2d) -> candle_core::Result<Self> {
        let cfg = *conv.config();
        let (c_in, c_out, kh, kw) = conv.weight().dims4()?;
        if kh != kw || cfg.stride != kh || cfg.padding != 0 || cfg.output_padding != 0 || cfg.dilation != 1 {
            candle_core::bail!("patch upsampling needs stride = kernel size and no padding");
        }
        let weight = conv
            .weight()
            .permute((0, 2, 3, 1))?
            .reshape((c_in, kh * kw * c_out))?
            .contiguous()?;
        Ok(Self {
            weight,
            bias: conv.bias().cloned(),
            k: kh,
            c_in,
            c_out,
        })
    }

    /// `[H, W, C_in]` → `[k·H, k·W, C_out]`.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (h, w, c) = x.dims3()?;
        if c != self.c_in {
            candle_core::bail!("upsampler expects {} channels, got {c}", self.c_in);
        }
        let k = self.k;
        let y = x
            .reshape((h * w, c))?
            .matmul(&self.weight)?
            .reshape((h, w, k, k, self.c_out))?
            .permute((0, 2, 1, 3, 4))?
            .reshape((h * k, w * k, self.c_out))?;
        match &self.bias {
            Some(b) => y.broadcast_add(b),
            None => Ok(y),
        }
    }
}

/// Interpolation matrix `[2·n_in, n_in]` of 1-D ×2 resampling with `align_corners=True` (the
/// taps of [`upsample_taps`] as rows).
fn interp_matrix(n_in: usize, dev: &Device) -> candle_core::Result<Tensor> {
    if n_in == 0 {
        candle_core::bail!("cannot upsample an empty axis");
    }
    let mut m = vec![0f32; 2 * n_in * n_in];
    for (row, (i0, i1, l0, l1)) in m.chunks_exact_mut(n_in).zip(upsample_taps(n_in)) {
        row[i0] += l0;
        row[i1] += l1;
    }
    Tensor::from_vec(m, (2 * n_in, n_in), dev)
}

/// Bilinear ×2 upsampling of `[H, W, C]` with `align_corners=True`, as two matrix products.
pub fn upsample2_align_corners(x: &Tensor) -> candle_core::Result<Tensor> {
    let (h, w, c) = x.dims3()?;
    let dev = x.device();
    let aw = interp_matrix(w, dev)?; // [2W, W]
    let ah = interp_matrix(h, dev)?; // [2H, H]
    let y = aw.broadcast_matmul(&x.contiguous()?)?; // [H, 2W, C]
    ah.matmul(&y.reshape((h, 2 * w * c))?)?.reshape((2 * h, 2 * w, c))
}

/// Output floats per band of the CPU 3x3 convolution: the band (about 4 MiB) stays in the cache
/// while its three accumulating matrix products run over it.
const BAND_OUT_FLOATS: usize = 1 << 20;

/// A channels-last `[h, w, c]` feature map in one buffer (the DPT's CPU path): `y` slowest, channel
/// fastest.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureMap {
    /// Rows.
    pub h: usize,
    /// Columns.
    pub w: usize,
    /// Channels.
    pub c: usize,
    /// `h·w·c` floats.
    pub data: Vec<f32>,
}

impl FeatureMap {
    /// A map over `data`; fails if the length is not `h·w·c`.
    pub fn new(h: usize, w: usize, c: usize, data: Vec<f32>) -> Result<Self> {
        if data.len() != h * w * c {
            return Err(MatcherError::Config(format!(
                "feature map {h}x{w}x{c} needs {} floats, got {}",
                h * w * c,
                data.len()
            )));
        }
        Ok(Self { h, w, c, data })
    }

    /// Copies a `[H, W, C]` f32 tensor.
    pub fn from_tensor(t: &Tensor) -> Result<Self> {
        let (h, w, c) = t.dims3()?;
        Self::new(h, w, c, t.flatten_all()?.to_vec1::<f32>()?)
    }

    /// The `[H, W, C]` tensor owning these floats.
    pub fn into_tensor(self, dev: &Device) -> Result<Tensor> {
        Ok(Tensor::from_vec(self.data, (self.h, self.w, self.c), dev)?)
    }

    /// The top-left `h × w` part (refinenet4's output cropped to the next grid).
    pub fn crop(&self, h: usize, w: usize) -> Result<Self> {
        if h > self.h || w > self.w {
            return Err(MatcherError::Config(format!(
                "cannot crop {}x{} to {h}x{w}",
                self.h, self.w
            )));
        }
        let mut data = Vec::with_capacity(h * w * self.c);
        for row in self.data.chunks_exact(self.w * self.c).take(h) {
            data.extend_from_slice(&row[..w * self.c]);
        }
        Self::new(h, w, self.c, data)
    }

    /// `self ← self + other` (same shape).
    pub fn add_assign(&mut self, other: &FeatureMap) -> Result<()> {
        if (self.h, self.w, self.c) != (other.h, other.w, other.c) {
            return Err(MatcherError::Config(format!(
                "cannot add a {}x{}x{} map to a {}x{}x{} one",
                other.h, other.w, other.c, self.h, self.w, self.c
            )));
        }
        self.data
            .par_chunks_mut(1 << 14)
            .zip(other.data.par_chunks(1 << 14))
            .for_each(|(a, b)| a.iter_mut().zip(b).for_each(|(a, b)| *a += b));
        Ok(())
    }

    /// Bilinear ×2 upsampling with `align_corners=True` (PyTorch's formula and operation order).
    pub fn upsample2(&self) -> Result<Self> {
        let (h, w, c) = (self.h, self.w, self.c);
        let mut out = vec![0f32; 4 * h * w * c];
        upsample2_rows(self, &mut out, 2 * w * c, 0)?;
        Self::new(2 * h, 2 * w, c, out)
    }
}

/// Source index pairs and weights of 1-D align-corners ×2 resampling: `(i0, i1, λ0, λ1)`.
fn upsample_taps(n_in: usize) -> Vec<(usize, usize, f32, f32)> {
    let n_out = 2 * n_in;
    let scale = if n_out > 1 {
        (n_in as f32 - 1.0) / (n_out as f32 - 1.0)
    } else {
        0.0
    };
    (0..n_out)
        .map(|o| {
            let src = scale * o as f32;
            let i0 = (src as usize).min(n_in - 1);
            let i1 = if i0 + 1 < n_in { i0 + 1 } else { i0 };
            let l1 = src - i0 as f32;
            (i0, i1, 1.0 - l1, l1)
        })
        .collect()
}

/// Writes the ×2 upsampling of `x` into `out`, output row `oy` starting at `oy·row_stride + offset`
/// (pixel `ox` right after pixel `ox - 1`): the padded input of a convolution is filled in place.
fn upsample2_rows(x: &FeatureMap, out: &mut [f32], row_stride: usize, offset: usize) -> Result<()> {
    let (h, w, c) = (x.h, x.w, x.c);
    if h == 0 || w == 0 {
        return Err(MatcherError::Config("cannot upsample an empty map".into()));
    }
    let (ty, tx) = (upsample_taps(h), upsample_taps(w));
    let rows = out.get_mut(offset..).unwrap_or_default();
    rows.par_chunks_mut(row_stride)
        .zip(ty.par_iter())
        .for_each(|(row, &(y0, y1, hy0, hy1))| {
            let (r0, r1) = (&x.data[y0 * w * c..][..w * c], &x.data[y1 * w * c..][..w * c]);
            for (px, &(x0, x1, lx0, lx1)) in row[..2 * w * c].chunks_exact_mut(c).zip(&tx) {
                let (a, b) = (&r0[x0 * c..][..c], &r0[x1 * c..][..c]);
                let (d, e) = (&r1[x0 * c..][..c], &r1[x1 * c..][..c]);
                for (i, o) in px.iter_mut().enumerate() {
                    *o = hy0 * (lx0 * a[i] + lx1 * b[i]) + hy1 * (lx0 * d[i] + lx1 * e[i]);
                }
            }
        });
    Ok(())
}

/// The input of a 3x3, stride-1, padding-1 convolution: the map with a one-pixel zero border and two
/// spare zero pixels at the end. Output pixel `(y, x)` of tap row `ky` reads padded pixels
/// `(y + ky)·(w + 2) + x + kx` for `kx = 0..3`: consecutive, so with output rows `w + 2` wide (two
/// junk columns) each tap row is one matrix product over overlapping rows of this buffer, and no
/// patch matrix is ever written.
#[derive(Debug, Clone)]
pub struct PaddedMap {
    h: usize,
    w: usize,
    c: usize,
    data: Vec<f32>,
}

impl PaddedMap {
    fn zeros(h: usize, w: usize, c: usize) -> Self {
        Self {
            h,
            w,
            c,
            data: vec![0f32; ((h + 2) * (w + 2) + 2) * c],
        }
    }

    /// `x` (through a ReLU with `relu`) inside a zero border.
    pub fn from_map(x: &FeatureMap, relu: bool) -> Self {
        let (h, w, c) = (x.h, x.w, x.c);
        let mut p = Self::zeros(h, w, c);
        let stride = (w + 2) * c;
        p.data[stride..][..h * stride]
            .par_chunks_mut(stride)
            .zip(x.data.par_chunks(w * c))
            .for_each(|(dst, src)| {
                let dst = &mut dst[c..][..w * c];
                if relu {
                    dst.iter_mut().zip(src).for_each(|(d, s)| *d = s.max(0.0));
                } else {
                    dst.copy_from_slice(src);
                }
            });
        p
    }

    /// The ×2 align-corners upsampling of `x` inside a zero border, written in place.
    pub fn upsample2(x: &FeatureMap) -> Result<Self> {
        let mut p = Self::zeros(2 * x.h, 2 * x.w, x.c);
        let stride = (2 * x.w + 2) * x.c;
        upsample2_rows(x, &mut p.data, stride, stride + x.c)?;
        Ok(p)
    }
}

/// Fills each `c`-float pixel of `out` with `bias` (zeros without one).
fn fill_bias(out: &mut [f32], bias: Option<&[f32]>, c: usize) {
    match bias {
        Some(b) => out.par_chunks_mut(c * 256).for_each(|chunk| {
            chunk.chunks_exact_mut(c).for_each(|px| px.copy_from_slice(b));
        }),
        None => out.fill(0.0),
    }
}

impl Conv2dNhwc {
    fn bias_floats<R>(&self, f: impl FnOnce(Option<&[f32]>) -> Result<R>) -> Result<R> {
        match &self.bias {
            Some(b) => with_floats(b, |b| f(Some(b))),
            None => f(None),
        }
    }

    /// CPU path: `conv(relu?(x)) + residual?` on a feature map.
    pub fn apply(
        &self,
        x: &FeatureMap,
        relu_input: bool,
        residual: Option<&FeatureMap>,
    ) -> Result<FeatureMap> {
        if x.c != self.c_in {
            return Err(MatcherError::Config(format!(
                "conv expects {} channels, got {}",
                self.c_in, x.c
            )));
        }
        if self.is_same_3x3() {
            return self.apply_padded(&PaddedMap::from_map(x, relu_input), residual);
        }
        let (ho, wo) = self.out_hw(x.h, x.w)?;
        if let Some(r) = residual
            && (r.h, r.w, r.c) != (ho, wo, self.c_out)
        {
            return Err(MatcherError::Config(
                "residual shape differs from the conv output".into(),
            ));
        }
        let relu_copy;
        let x = if relu_input {
            let mut y = x.clone();
            y.data.par_iter_mut().for_each(|v| *v = v.max(0.0));
            relu_copy = y;
            &relu_copy
        } else {
            x
        };
        let mut out = vec![0f32; ho * wo * self.c_out];
        self.bias_floats(|b| {
            fill_bias(&mut out, b, self.c_out);
            Ok(())
        })?;
        if let Some(r) = residual {
            out.par_iter_mut().zip(&r.data).for_each(|(o, r)| *o += r);
        }
        with_floats(&self.weight, |wt| {
            let b = MatRef::row_major(wt, self.k * self.k * self.c_in, self.c_out)?;
            if self.k == 1 && self.stride == 1 && self.padding == 0 {
                let a = MatRef::row_major(&x.data, x.h * x.w, x.c)?;
                let dst = MatMut::row_major(&mut out, ho * wo, self.c_out)?;
                return matmul(dst, a, b, true, Threads::All);
            }
            let kk = self.k * self.k * self.c_in;
            let rows_per_band = (BAND_FLOATS / (wo * kk).max(1)).clamp(1, ho);
            for (band, out_band) in out.chunks_mut(rows_per_band * wo * self.c_out).enumerate() {
                let y0 = band * rows_per_band;
                let y1 = (y0 + rows_per_band).min(ho);
                let col = self.patch_matrix(&x.data, (x.h, x.w), (y0, y1), wo);
                let a = MatRef::row_major(&col, (y1 - y0) * wo, kk)?;
                let dst = MatMut::row_major(out_band, (y1 - y0) * wo, self.c_out)?;
                matmul(dst, a, b, true, Threads::All)?;
            }
            Ok(())
        })?;
        FeatureMap::new(ho, wo, self.c_out, out)
    }

    fn is_same_3x3(&self) -> bool {
        self.k == 3 && self.stride == 1 && self.padding == 1
    }

    /// CPU 3x3 convolution of a padded map, `+ residual`.
    pub fn apply_padded(&self, x: &PaddedMap, residual: Option<&FeatureMap>) -> Result<FeatureMap> {
        let (h, w, co) = (x.h, x.w, self.c_out);
        if let Some(r) = residual
            && (r.h, r.w, r.c) != (h, w, co)
        {
            return Err(MatcherError::Config(
                "residual shape differs from the conv output".into(),
            ));
        }
        let mut out = vec![0f32; h * w * co];
        self.padded_bands(x, |y0, y1, wide| {
            for (r, src) in wide.chunks_exact((w + 2) * co).enumerate().take(y1 - y0) {
                let at = ((y0 + r) * w) * co;
                let dst = &mut out[at..][..w * co];
                dst.copy_from_slice(&src[..w * co]);
                if let Some(res) = residual {
                    dst.iter_mut()
                        .zip(&res.data[at..][..w * co])
                        .for_each(|(d, r)| *d += r);
                }
            }
            Ok(())
        })?;
        FeatureMap::new(h, w, co, out)
    }

    /// The 3x3 convolution of `x` band by band: `each(y0, y1, wide)` gets output rows `y0..y1`, each
    /// `w + 2` pixels wide (the last two are junk), bias added.
    pub fn padded_bands(
        &self,
        x: &PaddedMap,
        each: impl FnMut(usize, usize, &[f32]) -> Result<()>,
    ) -> Result<()> {
        if !self.is_same_3x3() || x.c != self.c_in {
            return Err(MatcherError::Config(format!(
                "padded input needs a 3x3 stride-1 padding-1 conv over {} channels",
                x.c
            )));
        }
        let rows_per_band = (BAND_OUT_FLOATS / ((x.w + 2) * self.c_out)).clamp(1, x.h.max(1));
        self.padded_bands_of(x, rows_per_band, each)
    }

    fn padded_bands_of(
        &self,
        x: &PaddedMap,
        rows_per_band: usize,
        mut each: impl FnMut(usize, usize, &[f32]) -> Result<()>,
    ) -> Result<()> {
        let (h, w, c, co) = (x.h, x.w, x.c, self.c_out);
        let wp = w + 2;
        let rows_per_band = rows_per_band.max(1);
        let mut wide = vec![0f32; rows_per_band * wp * co];
        with_floats(&self.weight, |wt| {
            self.bias_floats(|bias| {
                for y0 in (0..h).step_by(rows_per_band) {
                    let y1 = (y0 + rows_per_band).min(h);
                    let m = (y1 - y0) * wp;
                    let band = &mut wide[..m * co];
                    fill_bias(band, bias, co);
                    for ky in 0..3 {
                        // Rows overlap: row r covers padded pixels r, r+1, r+2 of tap row ky.
                        let a = MatRef::new(&x.data[(y0 + ky) * wp * c..], m, 3 * c, c, 1)?;
                        let b = MatRef::row_major(&wt[ky * 3 * c * co..][..3 * c * co], 3 * c, co)?;
                        matmul(MatMut::row_major(band, m, co)?, a, b, true, Threads::All)?;
                    }
                    each(y0, y1, band)?;
                }
                Ok(())
            })
        })
    }
}

/// CPU path of [`PatchUpsampleNhwc`].
impl PatchUpsampleNhwc {
    /// `[H, W, C_in]` → `[k·H, k·W, C_out]` on feature maps.
    pub fn apply(&self, x: &FeatureMap) -> Result<FeatureMap> {
        if x.c != self.c_in {
            return Err(MatcherError::Config(format!(
                "upsampler expects {} channels, got {}",
                self.c_in, x.c
            )));
        }
        let (k, co) = (self.k, self.c_out);
        let (h, w) = (x.h, x.w);
        // Pixel (y, x) of the input gives the k×k block of outputs at (k·y + i, k·x + j).
        let mut blocks = vec![0f32; h * w * k * k * co];
        with_floats(&self.weight, |wt| {
            let a = MatRef::row_major(&x.data, h * w, x.c)?;
            let b = MatRef::row_major(wt, x.c, k * k * co)?;
            matmul(
                MatMut::row_major(&mut blocks, h * w, k * k * co)?,
                a,
                b,
                false,
                Threads::All,
            )
        })?;
        let mut out = vec![0f32; h * w * k * k * co];
        let bias = match &self.bias {
            Some(b) => Some(b.to_vec1::<f32>()?),
            None => None,
        };
        out.par_chunks_mut(k * w * co).enumerate().for_each(|(oy, row)| {
            let (y, i) = (oy / k, oy % k);
            for (ox, px) in row.chunks_exact_mut(co).enumerate() {
                let (xx, j) = (ox / k, ox % k);
                px.copy_from_slice(&blocks[((y * w + xx) * k * k + i * k + j) * co..][..co]);
                if let Some(b) = &bias {
                    px.iter_mut().zip(b).for_each(|(p, b)| *p += b);
                }
            }
        });
        FeatureMap::new(k * h, k * w, co, out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;
    use candle_nn::{Conv2dConfig, ConvTranspose2dConfig, VarBuilder, VarMap};

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar()
            .unwrap()
    }

    fn to_nhwc(x: &Tensor) -> Tensor {
        x.squeeze(0)
            .unwrap()
            .permute((1, 2, 0))
            .unwrap()
            .contiguous()
            .unwrap()
    }

    /// A 5 → 7 channel convolution `c{i}` with `(kernel, stride, padding, bias)`.
    fn test_conv(
        vb: &VarBuilder,
        i: usize,
        (k, stride, padding, bias): (usize, usize, usize, bool),
    ) -> Conv2d {
        let cfg = Conv2dConfig {
            padding,
            stride,
            ..Default::default()
        };
        let name = format!("c{i}");
        if bias {
            candle_nn::conv2d(5, 7, k, cfg, vb.pp(&name)).unwrap()
        } else {
            candle_nn::conv2d_no_bias(5, 7, k, cfg, vb.pp(&name)).unwrap()
        }
    }

    /// Every kernel/stride/padding the DPT uses, on odd sizes, against candle's NCHW convolution.
    #[test]
    fn conv_matches_candle_nchw() {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        for (i, &(k, stride, padding, bias)) in [
            (3, 1, 1, true),
            (3, 2, 1, true),
            (3, 1, 1, false),
            (1, 1, 0, true),
            (3, 1, 0, true),
        ]
        .iter()
        .enumerate()
        {
            let conv = test_conv(&vb, i, (k, stride, padding, bias));
            let x = Tensor::randn(0f32, 1.0, (1, 5, 11, 13), &dev).unwrap();
            let want = to_nhwc(&conv.forward(&x).unwrap());
            let got = Conv2dNhwc::new(conv).unwrap().forward(&to_nhwc(&x)).unwrap();
            assert_eq!(got.dims(), want.dims(), "k={k} s={stride} p={padding}");
            assert!(max_abs_diff(&got, &want) < 1e-5, "k={k} s={stride} p={padding}");
        }
    }

    #[test]
    fn conv_bands_cover_every_row() {
        // A band budget smaller than one row of patches must still give one row per band.
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let cfg = Conv2dConfig {
            padding: 1,
            ..Default::default()
        };
        let conv = candle_nn::conv2d(3, 4, 3, cfg, vb.pp("c")).unwrap();
        let x = Tensor::randn(0f32, 1.0, (1, 3, 9, 4), &dev).unwrap();
        let want = to_nhwc(&conv.forward(&x).unwrap());
        let nhwc = Conv2dNhwc::new(conv).unwrap();
        let data = to_nhwc(&x).flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let mut rows = Vec::new();
        for y in 0..9 {
            rows.extend(nhwc.patch_matrix(&data, (9, 4), (y, y + 1), 4));
        }
        let col = Tensor::from_vec(rows, (36, 27), &dev).unwrap();
        let got = col
            .matmul(&nhwc.weight)
            .unwrap()
            .broadcast_add(nhwc.bias.as_ref().unwrap())
            .unwrap();
        assert!(max_abs_diff(&got.reshape((9, 4, 4)).unwrap(), &want) < 1e-5);
    }

    #[test]
    fn band_tail_equals_the_unfused_sequence() {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let cfg = Conv2dConfig {
            padding: 1,
            ..Default::default()
        };
        let c3 = Conv2dNhwc::new(candle_nn::conv2d(4, 6, 3, cfg, vb.pp("a")).unwrap()).unwrap();
        let c1 =
            Conv2dNhwc::new(candle_nn::conv2d(6, 2, 1, Default::default(), vb.pp("b")).unwrap()).unwrap();
        let x = Tensor::randn(0f32, 1.0, (7, 9, 4), &dev).unwrap();
        let want = c1.forward(&c3.forward(&x).unwrap().relu().unwrap()).unwrap();
        let tail = |band: &Tensor| c1.forward(&band.relu()?.unsqueeze(0)?)?.squeeze(0);
        let got = c3.forward_then(&x, tail).unwrap();
        assert_eq!(got.dims(), &[7, 9, 2]);
        assert!(max_abs_diff(&got, &want) < 1e-6);
    }

    #[test]
    fn patch_upsample_matches_conv_transpose() {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        for k in [2, 4] {
            let cfg = ConvTranspose2dConfig {
                stride: k,
                ..Default::default()
            };
            let ct = candle_nn::conv_transpose2d(6, 3, k, cfg, vb.pp(format!("t{k}"))).unwrap();
            let x = Tensor::randn(0f32, 1.0, (1, 6, 5, 7), &dev).unwrap();
            let want = to_nhwc(&ct.forward(&x).unwrap());
            let got = PatchUpsampleNhwc::new(&ct)
                .unwrap()
                .forward(&to_nhwc(&x))
                .unwrap();
            assert_eq!(got.dims(), want.dims());
            assert!(max_abs_diff(&got, &want) < 1e-5, "k={k}");
        }
    }

    fn map_of(t: &Tensor) -> FeatureMap {
        FeatureMap::from_tensor(t).unwrap()
    }

    fn map_diff(a: &FeatureMap, b: &Tensor) -> f32 {
        assert_eq!(&[a.h, a.w, a.c], b.dims());
        let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        a.data
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    /// The CPU path of every convolution shape, with the input ReLU and the residual, against the
    /// tensor path (itself tested against candle's NCHW convolution above).
    #[test]
    fn cpu_conv_matches_the_tensor_path() {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        for (i, &(k, stride, padding, bias)) in [
            (3, 1, 1, true),
            (3, 2, 1, true),
            (3, 1, 1, false),
            (1, 1, 0, true),
        ]
        .iter()
        .enumerate()
        {
            let conv = test_conv(&vb, i, (k, stride, padding, bias));
            let conv = Conv2dNhwc::new(conv).unwrap();
            let x = Tensor::randn(0f32, 1.0, (11, 13, 5), &dev).unwrap();
            let plain = conv.forward(&x).unwrap();
            let (ho, wo, _) = plain.dims3().unwrap();
            let res = Tensor::randn(0f32, 1.0, (ho, wo, 7), &dev).unwrap();
            let want = (conv.forward(&x.relu().unwrap()).unwrap() + &res).unwrap();
            let got = conv.apply(&map_of(&x), true, Some(&map_of(&res))).unwrap();
            assert!(map_diff(&got, &want) < 1e-5, "k={k} s={stride} p={padding}");
            let got = conv.apply(&map_of(&x), false, None).unwrap();
            assert!(map_diff(&got, &plain) < 1e-5, "k={k} s={stride} p={padding}");
        }
    }

    #[test]
    fn padded_bands_of_any_height_cover_every_row() {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let cfg = Conv2dConfig {
            padding: 1,
            ..Default::default()
        };
        let conv = Conv2dNhwc::new(candle_nn::conv2d(3, 4, 3, cfg, vb.pp("c")).unwrap()).unwrap();
        let x = Tensor::randn(0f32, 1.0, (9, 5, 3), &dev).unwrap();
        let want = conv
            .forward(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let padded = PaddedMap::from_map(&map_of(&x), false);
        for rows in [1, 2, 4, 9, 20] {
            let mut got = Vec::new();
            let mut next = 0;
            conv.padded_bands_of(&padded, rows, |y0, y1, wide| {
                assert_eq!(y0, next);
                next = y1;
                for row in wide.chunks_exact(7 * 4).take(y1 - y0) {
                    got.extend_from_slice(&row[..5 * 4]);
                }
                Ok(())
            })
            .unwrap();
            assert_eq!(next, 9);
            let e = got
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert_eq!(got.len(), want.len());
            assert!(e < 1e-5, "{rows} rows per band: {e}");
        }
    }

    #[test]
    fn cpu_upsampling_matches_the_tensor_path() {
        let dev = Device::Cpu;
        for (h, w) in [(1, 1), (4, 6), (5, 3)] {
            let x = Tensor::randn(0f32, 1.0, (h, w, 3), &dev).unwrap();
            let want = upsample2_align_corners(&x).unwrap();
            assert!(map_diff(&map_of(&x).upsample2().unwrap(), &want) < 1e-5);
            // In a zero border: the convolution of it equals the convolution of the plain map.
            let padded = PaddedMap::upsample2(&map_of(&x)).unwrap();
            let plain = PaddedMap::from_map(&map_of(&want), false);
            assert_eq!(padded.data.len(), plain.data.len());
            let e = padded
                .data
                .iter()
                .zip(&plain.data)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(e < 1e-5, "{h}x{w}: {e}");
        }
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        for k in [2, 4] {
            let cfg = ConvTranspose2dConfig {
                stride: k,
                ..Default::default()
            };
            let ct = candle_nn::conv_transpose2d(6, 3, k, cfg, vb.pp(format!("t{k}"))).unwrap();
            let up = PatchUpsampleNhwc::new(&ct).unwrap();
            let x = Tensor::randn(0f32, 1.0, (5, 7, 6), &dev).unwrap();
            assert!(map_diff(&up.apply(&map_of(&x)).unwrap(), &up.forward(&x).unwrap()) < 1e-5);
        }
    }

    #[test]
    fn feature_maps_check_their_shapes() {
        assert!(FeatureMap::new(2, 3, 4, vec![0.0; 23]).is_err());
        let mut a = FeatureMap::new(2, 3, 4, vec![1.0; 24]).unwrap();
        let b = FeatureMap::new(3, 2, 4, vec![1.0; 24]).unwrap();
        assert!(a.add_assign(&b).is_err());
        assert!(a.crop(3, 3).is_err());
        let c = a.crop(1, 2).unwrap();
        assert_eq!((c.h, c.w, c.c, c.data.len()), (1, 2, 4, 8));
        a.add_assign(&a.clone()).unwrap();
        assert!(a.data.iter().all(|&v| v == 2.0));
    }

    #[test]
    fn upsample_matches_the_nchw_reference() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (1, 3, 4, 6), &dev).unwrap();
        // Reference: PyTorch's align_corners=True bilinear, written out per output pixel.
        let src = x.squeeze(0).unwrap().to_vec3::<f32>().unwrap();
        let got = upsample2_align_corners(&to_nhwc(&x))
            .unwrap()
            .to_vec3::<f32>()
            .unwrap();
        let (h, w) = (4usize, 6usize);
        for oy in 0..2 * h {
            for ox in 0..2 * w {
                let sy = oy as f32 * (h - 1) as f32 / (2 * h - 1) as f32;
                let sx = ox as f32 * (w - 1) as f32 / (2 * w - 1) as f32;
                let (y0, x0) = (sy.floor() as usize, sx.floor() as usize);
                let (y1, x1) = ((y0 + 1).min(h - 1), (x0 + 1).min(w - 1));
                let (fy, fx) = (sy - y0 as f32, sx - x0 as f32);
                for c in 0..3 {
                    let s = &src[c];
                    let want = (1.0 - fy) * ((1.0 - fx) * s[y0][x0] + fx * s[y0][x1])
                        + fy * ((1.0 - fx) * s[y1][x0] + fx * s[y1][x1]);
                    assert!((got[oy][ox][c] - want).abs() < 1e-5);
                }
            }
        }
    }
}
