//! MASt3R downstream heads (paper §III-A): the DPT regression head (3D points + confidence logit),
//! the local-feature MLP (24-dim descriptors + descriptor-confidence logit, pixel-shuffled by the
//! patch size) and the post-processing to channels-last outputs.
//!
//! The head is independent of the backbone types: it takes the head input list
//! `[encoder output, decoder layer 1, …, decoder layer D (after dec_norm)]`, each `[1, N, C]`, the
//! token grid `(h, w)` and the image size `(H, W) = (h·P, w·P)`.
//!
//! Weights use the official names (`downstream_head1.dpt.*`, `downstream_head1.head_local_features.*`,
//! and the same under `downstream_head2`).

use candle_core::{D, DType, Device, Tensor};
use candle_nn::{Conv2dConfig, ConvTranspose2dConfig, Linear, Module, VarBuilder};

use crate::nhwc::{Conv2dNhwc, FeatureMap, PaddedMap, PatchUpsampleNhwc, upsample2_align_corners};
use crate::weights::MatcherError;

/// Errors of the heads.
#[derive(Debug, thiserror::Error)]
pub enum HeadError {
    /// A candle operation or weight lookup failed.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    /// The inputs do not match the configuration.
    #[error("bad head input: {0}")]
    BadInput(String),
    /// A CPU kernel failed (shapes, buffers).
    #[error(transparent)]
    Kernel(#[from] MatcherError),
}

/// Result alias of this module.
pub type Result<T> = std::result::Result<T, HeadError>;

/// Sizes of one MASt3R head (`Cat_MLP_LocalFeatures_DPT_Pts3d`).
#[derive(Debug, Clone, PartialEq)]
pub struct HeadConfig {
    /// DPT fusion width (`feature_dim`).
    pub feature_dim: usize,
    /// Width before the final 1x1 conv of the DPT head (`last_dim`).
    pub last_dim: usize,
    /// Channels after `act_postprocess` for the four hooked layers.
    pub layer_dims: [usize; 4],
    /// Indices into the head input list (`[0, D*2/4, D*3/4, D]`).
    pub hooks: [usize; 4],
    /// Token widths of the hooked layers (`[enc, dec, dec, dec]`).
    pub dim_tokens: [usize; 4],
    /// Encoder width (first part of the local-feature MLP input).
    pub enc_dim: usize,
    /// Decoder width (second part of the local-feature MLP input).
    pub dec_dim: usize,
    /// Hidden width of the local-feature MLP.
    pub local_feat_hidden: usize,
    /// Descriptor dimension (the MLP also outputs one confidence channel).
    pub desc_dim: usize,
    /// Patch size (pixel-shuffle factor and the DPT's total upsampling).
    pub patch_size: usize,
}

impl HeadConfig {
    /// The released `MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric` head.
    pub fn released() -> Self {
        Self {
            feature_dim: 256,
            last_dim: 128,
            layer_dims: [96, 192, 384, 768],
            hooks: [0, 6, 9, 12],
            dim_tokens: [1024, 768, 768, 768],
            enc_dim: 1024,
            dec_dim: 768,
            local_feat_hidden: 7168,
            desc_dim: 24,
            patch_size: 16,
        }
    }

    /// The `mast3r-tiny` parity fixture head.
    pub fn tiny_fixture() -> Self {
        Self {
            feature_dim: 32,
            last_dim: 16,
            layer_dims: [8, 16, 32, 64],
            hooks: [0, 2, 3, 4],
            dim_tokens: [64, 48, 48, 48],
            enc_dim: 64,
            dec_dim: 48,
            local_feat_hidden: 168,
            desc_dim: 24,
            patch_size: 16,
        }
    }

    /// Output width of the local-feature MLP: `(desc_dim + 1) · patch_size²`.
    pub fn local_feat_out(&self) -> usize {
        (self.desc_dim + 1) * self.patch_size * self.patch_size
    }
}

/// A 2-D convolution with the official weight names under `vb`, run channels-last.
fn conv(
    c_in: usize,
    c_out: usize,
    k: usize,
    cfg: Conv2dConfig,
    bias: bool,
    vb: VarBuilder,
) -> Result<Conv2dNhwc> {
    let conv = if bias {
        candle_nn::conv2d(c_in, c_out, k, cfg, vb)?
    } else {
        candle_nn::conv2d_no_bias(c_in, c_out, k, cfg, vb)?
    };
    Ok(Conv2dNhwc::new(conv)?)
}

/// Zero padding 1, stride 1: the DPT's 3x3 convolutions.
const SAME: Conv2dConfig = Conv2dConfig {
    padding: 1,
    stride: 1,
    dilation: 1,
    groups: 1,
    cudnn_fwd_algo: None,
};

/// `x + conv2(relu(conv1(relu(x))))`.
#[derive(Debug)]
struct ResidualUnit {
    conv1: Conv2dNhwc,
    conv2: Conv2dNhwc,
}

impl ResidualUnit {
    fn load(f: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            conv1: conv(f, f, 3, SAME, true, vb.pp("conv1"))?,
            conv2: conv(f, f, 3, SAME, true, vb.pp("conv2"))?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.conv1.forward(&x.relu()?)?;
        let y = self.conv2.forward(&y.relu()?)?;
        Ok((y + x)?)
    }

    /// CPU path: the ReLUs happen while padding, the residual while storing the output.
    fn apply(&self, x: &FeatureMap) -> Result<FeatureMap> {
        let y = self.conv1.apply(x, true, None)?;
        Ok(self.conv2.apply(&y, true, Some(x))?)
    }
}

/// DPT feature-fusion block.
#[derive(Debug)]
struct FusionBlock {
    /// Absent for `refinenet4` (its `resConfUnit1` is never used).
    res1: Option<ResidualUnit>,
    res2: ResidualUnit,
    out_conv: Conv2dNhwc,
}

impl FusionBlock {
    fn load(f: usize, with_skip: bool, vb: VarBuilder) -> Result<Self> {
        let res1 = if with_skip {
            Some(ResidualUnit::load(f, vb.pp("resConfUnit1"))?)
        } else {
            None
        };
        Ok(Self {
            res1,
            res2: ResidualUnit::load(f, vb.pp("resConfUnit2"))?,
            out_conv: conv(f, f, 1, Default::default(), true, vb.pp("out_conv"))?,
        })
    }

    fn forward(&self, x: &Tensor, skip: Option<&Tensor>) -> Result<Tensor> {
        let mut out = x.clone();
        if let (Some(res1), Some(skip)) = (&self.res1, skip) {
            out = (out + res1.forward(skip)?)?;
        }
        let out = self.res2.forward(&out)?;
        let out = upsample2_align_corners(&out)?;
        Ok(self.out_conv.forward(&out)?)
    }

    /// CPU path of [`Self::forward`].
    fn apply(&self, x: &FeatureMap, skip: Option<&FeatureMap>) -> Result<FeatureMap> {
        let out = match (&self.res1, skip) {
            (Some(res1), Some(skip)) => {
                let mut out = x.clone();
                out.add_assign(&res1.apply(skip)?)?;
                self.res2.apply(&out)?
            }
            _ => self.res2.apply(x)?,
        };
        Ok(self.out_conv.apply(&out.upsample2()?, false, None)?)
    }
}

/// Second stage of `act_postprocess`.
#[derive(Debug)]
enum Resample {
    Up(PatchUpsampleNhwc),
    None,
    Down(Conv2dNhwc),
}

/// The DPT adapter (`DPTOutputAdapter_fix`) with the pts3d+conf head.
#[derive(Debug)]
struct Dpt {
    act_conv: Vec<Conv2dNhwc>,
    act_resample: Vec<Resample>,
    layer_rn: Vec<Conv2dNhwc>,
    /// refinenet1..4.
    refinenet: Vec<FusionBlock>,
    head0: Conv2dNhwc,
    head2: Conv2dNhwc,
    head4: Conv2dNhwc,
}

/// Intermediate tensors of one DPT pass (all `[1, C, h, w]` views of channels-last data), for
/// parity tests.
#[derive(Debug, Clone)]
pub struct DptIntermediates {
    /// Outputs of `act_postprocess.{0..3}`.
    pub act_postprocess: Vec<Tensor>,
    /// Outputs of `scratch.layer{1..4}_rn`.
    pub layer_rn: Vec<Tensor>,
    /// Output of `refinenet4` before the crop.
    pub refinenet4: Tensor,
    /// Output of refinenet3.
    pub refinenet3: Tensor,
    /// Output of refinenet2.
    pub refinenet2: Tensor,
    /// Output of refinenet1.
    pub refinenet1: Tensor,
    /// Output of the DPT head `[1, 4, H, W]`.
    pub head: Tensor,
}

impl Dpt {
    fn load(cfg: &HeadConfig, vb: VarBuilder) -> Result<Self> {
        let f = cfg.feature_dim;
        let ap = vb.pp("act_postprocess");
        let mut act_conv = Vec::with_capacity(4);
        let mut act_resample = Vec::with_capacity(4);
        for i in 0..4 {
            let d = cfg.layer_dims[i];
            let api = ap.pp(i.to_string());
            act_conv.push(conv(
                cfg.dim_tokens[i],
                d,
                1,
                Default::default(),
                true,
                api.pp("0"),
            )?);
            let r = match i {
                0 | 1 => {
                    let k = if i == 0 { 4 } else { 2 };
                    let c = ConvTranspose2dConfig {
                        stride: k,
                        ..Default::default()
                    };
                    let ct = candle_nn::conv_transpose2d(d, d, k, c, api.pp("1"))?;
                    Resample::Up(PatchUpsampleNhwc::new(&ct)?)
                }
                2 => Resample::None,
                _ => {
                    let c = Conv2dConfig {
                        padding: 1,
                        stride: 2,
                        ..Default::default()
                    };
                    Resample::Down(conv(d, d, 3, c, true, api.pp("1"))?)
                }
            };
            act_resample.push(r);
        }
        let sc = vb.pp("scratch");
        let mut layer_rn = Vec::with_capacity(4);
        for i in 0..4 {
            let name = format!("layer{}_rn", i + 1);
            layer_rn.push(conv(cfg.layer_dims[i], f, 3, SAME, false, sc.pp(name))?);
        }
        let mut refinenet = Vec::with_capacity(4);
        for i in 1..=4 {
            refinenet.push(FusionBlock::load(f, i != 4, sc.pp(format!("refinenet{i}")))?);
        }
        let hv = vb.pp("head");
        Ok(Self {
            act_conv,
            act_resample,
            layer_rn,
            refinenet,
            head0: conv(f, f / 2, 3, SAME, true, hv.pp("0"))?,
            head2: conv(f / 2, cfg.last_dim, 3, SAME, true, hv.pp("2"))?,
            head4: conv(cfg.last_dim, 4, 1, Default::default(), true, hv.pp("4"))?,
        })
    }

    /// Runs the DPT; the head output is channels-last `[H, W, 4]`.
    fn forward(
        &self,
        cfg: &HeadConfig,
        list: &[Tensor],
        grid: (usize, usize),
    ) -> Result<(DptIntermediates, Tensor)> {
        let mut act = Vec::with_capacity(4);
        let mut rn = Vec::with_capacity(4);
        for i in 0..4 {
            let x = hook_grid(cfg, list, grid, i)?;
            let x = self.act_conv[i].forward(&x)?;
            let x = match &self.act_resample[i] {
                Resample::Up(ct) => ct.forward(&x)?,
                Resample::None => x,
                Resample::Down(cv) => cv.forward(&x)?,
            };
            rn.push(self.layer_rn[i].forward(&x)?);
            act.push(x);
        }
        let p4_full = self.refinenet[3].forward(&rn[3], None)?;
        let (h2, w2, _) = rn[2].dims3()?;
        let p4 = p4_full.narrow(0, 0, h2)?.narrow(1, 0, w2)?.contiguous()?;
        let p3 = self.refinenet[2].forward(&p4, Some(&rn[2]))?;
        let p2 = self.refinenet[1].forward(&p3, Some(&rn[1]))?;
        let p1 = self.refinenet[0].forward(&p2, Some(&rn[0]))?;
        let y = self.head0.forward(&p1)?;
        let y = upsample2_align_corners(&y)?;
        // head.2 → ReLU → head.4 band by band: the 128-channel full-resolution map is never stored.
        let tail = |band: &Tensor| self.head4.forward(&band.relu()?.unsqueeze(0)?)?.squeeze(0);
        let head = self.head2.forward_then(&y, tail)?;
        let nchw = |t: &Tensor| t.permute((2, 0, 1))?.unsqueeze(0);
        let inter = DptIntermediates {
            act_postprocess: act.iter().map(nchw).collect::<candle_core::Result<_>>()?,
            layer_rn: rn.iter().map(nchw).collect::<candle_core::Result<_>>()?,
            refinenet4: nchw(&p4_full)?,
            refinenet3: nchw(&p3)?,
            refinenet2: nchw(&p2)?,
            refinenet1: nchw(&p1)?,
            head: nchw(&head)?,
        };
        Ok((inter, head))
    }

    /// [`Self::forward`] on the CPU through [`crate::kernels`]: feature maps in plain buffers, 3x3
    /// convolutions without patch matrices, ReLUs, residuals and biases folded into the
    /// convolutions, upsampling written straight into the next convolution's padded input.
    fn forward_cpu(
        &self,
        cfg: &HeadConfig,
        list: &[Tensor],
        grid: (usize, usize),
    ) -> Result<(DptIntermediates, Tensor)> {
        let mut act = Vec::with_capacity(4);
        let mut rn = Vec::with_capacity(4);
        for i in 0..4 {
            let x = FeatureMap::from_tensor(&hook_grid(cfg, list, grid, i)?)?;
            let x = self.act_conv[i].apply(&x, false, None)?;
            let x = match &self.act_resample[i] {
                Resample::Up(ct) => ct.apply(&x)?,
                Resample::None => x,
                Resample::Down(cv) => cv.apply(&x, false, None)?,
            };
            rn.push(self.layer_rn[i].apply(&x, false, None)?);
            act.push(x);
        }
        let p4_full = self.refinenet[3].apply(&rn[3], None)?;
        let p4 = p4_full.crop(rn[2].h, rn[2].w)?;
        let p3 = self.refinenet[2].apply(&p4, Some(&rn[2]))?;
        let p2 = self.refinenet[1].apply(&p3, Some(&rn[1]))?;
        let p1 = self.refinenet[0].apply(&p2, Some(&rn[0]))?;
        let y = self.head0.apply(&p1, false, None)?;
        // head.2 → ReLU → head.4 band by band: the 128-channel full-resolution map is never stored.
        let up = PaddedMap::upsample2(&y)?;
        let (h, w, c2) = (2 * y.h, 2 * y.w, cfg.last_dim);
        let mut head = Vec::with_capacity(h * w * 4);
        let mut relu_band = Vec::new();
        self.head2.padded_bands(&up, |y0, y1, wide| {
            relu_band.clear();
            for row in wide.chunks_exact((w + 2) * c2).take(y1 - y0) {
                relu_band.extend(row[..w * c2].iter().map(|v| v.max(0.0)));
            }
            let band = FeatureMap::new(y1 - y0, w, c2, std::mem::take(&mut relu_band))?;
            head.extend_from_slice(&self.head4.apply(&band, false, None)?.data);
            relu_band = band.data;
            Ok(())
        })?;
        let dev = Device::Cpu;
        let nchw =
            |m: FeatureMap| -> Result<Tensor> { Ok(m.into_tensor(&dev)?.permute((2, 0, 1))?.unsqueeze(0)?) };
        let head = FeatureMap::new(h, w, 4, head)?.into_tensor(&dev)?;
        let inter = DptIntermediates {
            act_postprocess: act.into_iter().map(nchw).collect::<Result<_>>()?,
            layer_rn: rn.into_iter().map(nchw).collect::<Result<_>>()?,
            refinenet4: nchw(p4_full)?,
            refinenet3: nchw(p3)?,
            refinenet2: nchw(p2)?,
            refinenet1: nchw(p1)?,
            head: head.permute((2, 0, 1))?.unsqueeze(0)?,
        };
        Ok((inter, head))
    }
}

/// Head input `i` (`cfg.hooks[i]` of `list`) as the `[h, w, C]` token grid, shape-checked.
fn hook_grid(cfg: &HeadConfig, list: &[Tensor], (gh, gw): (usize, usize), i: usize) -> Result<Tensor> {
    let t = list
        .get(cfg.hooks[i])
        .ok_or_else(|| HeadError::BadInput(format!("hook {} beyond list of {}", cfg.hooks[i], list.len())))?;
    let (b, n, c) = t.dims3()?;
    if b != 1 || n != gh * gw || c != cfg.dim_tokens[i] {
        return Err(HeadError::BadInput(format!(
            "layer {} has shape [{b}, {n}, {c}], expected [1, {}, {}]",
            cfg.hooks[i],
            gh * gw,
            cfg.dim_tokens[i]
        )));
    }
    // b (nh nw) c -> nh nw c
    Ok(t.reshape((gh, gw, c))?)
}

/// Everything one head computes, before and after post-processing.
#[derive(Debug, Clone)]
pub struct HeadTrace {
    /// DPT intermediates.
    pub dpt: DptIntermediates,
    /// Raw local-feature MLP output `[1, N, (desc_dim+1)·P²]`.
    pub local_features: Tensor,
    /// DPT channels followed by the pixel-shuffled local channels, `[1, 4 + desc_dim + 1, H, W]`.
    pub pre_postprocess: Tensor,
    /// Post-processed outputs.
    pub output: HeadOutput,
}

/// Post-processed, channels-last outputs of one head (row-major pixels, `y` slow).
#[derive(Debug, Clone, PartialEq)]
pub struct HeadOutput {
    /// Image height in pixels.
    pub height: usize,
    /// Image width in pixels.
    pub width: usize,
    /// Descriptor dimension.
    pub desc_dim: usize,
    /// `[H, W, 3]` points (for head 2: in the first image's frame).
    pub pts3d: Vec<f32>,
    /// `[H, W]` confidence, `1 + exp(·)`.
    pub conf: Vec<f32>,
    /// `[H, W, desc_dim]` unit descriptors.
    pub desc: Vec<f32>,
    /// `[H, W]` descriptor confidence, `exp(·)`.
    pub desc_conf: Vec<f32>,
}

/// One MASt3R head: DPT + local-feature MLP.
#[derive(Debug)]
pub struct MastHead {
    cfg: HeadConfig,
    dpt: Dpt,
    fc1: Linear,
    fc2: Linear,
    /// The DPT on [`crate::kernels`] when the inputs are on the CPU, rather than candle's ops.
    cpu_kernels: bool,
}

impl MastHead {
    /// Loads a head from `vb` rooted at e.g. `downstream_head1`.
    pub fn load(cfg: &HeadConfig, vb: VarBuilder) -> Result<Self> {
        let dpt = Dpt::load(cfg, vb.pp("dpt"))?;
        let lf = vb.pp("head_local_features");
        let fc1 = candle_nn::linear(cfg.enc_dim + cfg.dec_dim, cfg.local_feat_hidden, lf.pp("fc1"))?;
        let fc2 = candle_nn::linear(cfg.local_feat_hidden, cfg.local_feat_out(), lf.pp("fc2"))?;
        Ok(Self {
            cfg: cfg.clone(),
            dpt,
            fc1,
            fc2,
            cpu_kernels: true,
        })
    }

    /// Loads head `index` (1 or 2) from a safetensors buffer with the official names.
    pub fn from_safetensors_bytes(cfg: &HeadConfig, bytes: Vec<u8>, index: usize) -> Result<Self> {
        let vb = VarBuilder::from_buffered_safetensors(bytes, DType::F32, &Device::Cpu)?;
        Self::load(cfg, vb.pp(format!("downstream_head{index}")))
    }

    /// The same head computing its DPT with candle's tensor operations on every device (the path
    /// non-CPU devices take), so tests can compare it with the CPU kernels.
    pub fn with_candle_ops(mut self) -> Self {
        self.cpu_kernels = false;
        self
    }

    /// The configuration.
    pub fn config(&self) -> &HeadConfig {
        &self.cfg
    }

    /// Runs the head and post-processing.
    pub fn forward(
        &self,
        list: &[Tensor],
        grid: (usize, usize),
        image_hw: (usize, usize),
    ) -> Result<HeadOutput> {
        Ok(self.forward_trace(list, grid, image_hw)?.output)
    }

    /// Runs the head, keeping the intermediates.
    pub fn forward_trace(
        &self,
        list: &[Tensor],
        grid: (usize, usize),
        image_hw: (usize, usize),
    ) -> Result<HeadTrace> {
        let cfg = &self.cfg;
        let (gh, gw) = grid;
        let p = cfg.patch_size;
        if image_hw != (gh * p, gw * p) {
            return Err(HeadError::BadInput(format!(
                "image {image_hw:?} is not the token grid {grid:?} times {p}"
            )));
        }
        let (first, last) = match (list.first(), list.last()) {
            (Some(f), Some(l)) if list.len() >= 2 => (f, l),
            _ => return Err(HeadError::BadInput("head input list too short".into())),
        };
        let (dpt, dpt_head) = if self.cpu_kernels && matches!(first.device(), Device::Cpu) {
            self.dpt.forward_cpu(cfg, list, grid)?
        } else {
            self.dpt.forward(cfg, list, grid)?
        };
        let (local, shuffled) = self.local_features(first, last, grid)?;
        let pre = Tensor::cat(&[&dpt_head, &shuffled], 2)?;
        let output = postprocess_channels_last(&pre, cfg.desc_dim)?;
        let pre = pre.permute((2, 0, 1))?.unsqueeze(0)?;
        Ok(HeadTrace {
            dpt,
            local_features: local,
            pre_postprocess: pre,
            output,
        })
    }
}

impl MastHead {
    /// Only the descriptors and their confidences (what matching reads): the local-feature MLP
    /// without the DPT, the same numbers as [`Self::forward`]'s.
    pub fn descriptors(
        &self,
        list: &[Tensor],
        grid: (usize, usize),
        image_hw: (usize, usize),
    ) -> Result<HeadDescriptors> {
        let p = self.cfg.patch_size;
        if image_hw != (grid.0 * p, grid.1 * p) {
            return Err(HeadError::BadInput(format!(
                "image {image_hw:?} is not the token grid {grid:?} times {p}"
            )));
        }
        let (first, last) = match (list.first(), list.last()) {
            (Some(f), Some(l)) if list.len() >= 2 => (f, l),
            _ => return Err(HeadError::BadInput("head input list too short".into())),
        };
        let (local, _) = self.local_features(first, last, grid)?;
        let local = local.flatten_all()?.to_vec1::<f32>()?;
        descriptors_from_local(&local, grid, self.cfg.patch_size, self.cfg.desc_dim)
    }

    /// The local-feature MLP on `cat(enc, dec)` tokens (`[1, N, ·]`): its raw output `[1, N,
    /// (desc_dim+1)·P²]` and that pixel-shuffled, channels last `[H, W, desc_dim + 1]`.
    fn local_features(
        &self,
        first: &Tensor,
        last: &Tensor,
        (gh, gw): (usize, usize),
    ) -> Result<(Tensor, Tensor)> {
        let p = self.cfg.patch_size;
        // Local features: cat(enc, dec) -> fc1 -> GELU(erf) -> fc2.
        let x = Tensor::cat(&[first, last], D::Minus1)?;
        let local = self.fc2.forward(&gelu_erf(&self.fc1.forward(&x)?)?)?; // [1, N, 6400]
        let c_loc = self.cfg.desc_dim + 1;
        // Pixel shuffle: channel c·P² + i·P + j of token (y, x) -> channel c at (P·y+i, P·x+j),
        // channels last.
        let shuffled = local
            .reshape((gh, gw, c_loc, p, p))?
            .permute((0, 3, 1, 4, 2))?
            .reshape((gh * p, gw * p, c_loc))?;
        Ok((local, shuffled))
    }
}

/// The descriptor half of a head's outputs ([`MastHead::descriptors`]), channels last.
#[derive(Debug, Clone, PartialEq)]
pub struct HeadDescriptors {
    pub height: usize,
    pub width: usize,
    pub desc_dim: usize,
    /// `[H, W, desc_dim]` unit descriptors.
    pub desc: Vec<f32>,
    /// `[H, W]` descriptor confidence, `exp(·)`.
    pub desc_conf: Vec<f32>,
}

impl From<HeadOutput> for HeadDescriptors {
    fn from(o: HeadOutput) -> Self {
        Self {
            height: o.height,
            width: o.width,
            desc_dim: o.desc_dim,
            desc: o.desc,
            desc_conf: o.desc_conf,
        }
    }
}

/// The descriptors of a head's raw local-feature MLP output (`[N, (desc_dim+1)·P²]` for the
/// tokens of `grid`, row-major): pixel-shuffled (channel `c·P² + i·P + j` of token `(y, x)` is
/// channel `c` of pixel `(P·y + i, P·x + j)`) and post-processed, as [`MastHead::forward`] does.
pub fn descriptors_from_local(
    local: &[f32],
    (gh, gw): (usize, usize),
    patch: usize,
    desc_dim: usize,
) -> Result<HeadDescriptors> {
    let (p, c) = (patch, desc_dim + 1);
    if local.len() != gh * gw * c * p * p {
        return Err(HeadError::BadInput(format!(
            "{} local-feature values for a {gh} × {gw} grid of {c} channels of {p} × {p}",
            local.len()
        )));
    }
    let (h, w) = (gh * p, gw * p);
    let (mut desc, mut desc_conf) = (Vec::with_capacity(desc_dim * h * w), Vec::with_capacity(h * w));
    let mut px = vec![0f32; c];
    for y in 0..h {
        for x in 0..w {
            let token = &local[((y / p) * gw + x / p) * c * p * p..][..c * p * p];
            let within = (y % p) * p + x % p;
            for (ch, v) in px.iter_mut().enumerate() {
                *v = token[ch * p * p + within];
            }
            push_descriptor(&px, desc_dim, &mut desc, &mut desc_conf);
        }
    }
    Ok(HeadDescriptors {
        height: h,
        width: w,
        desc_dim,
        desc,
        desc_conf,
    })
}

/// The points and confidences of a DPT's raw `[H, W, 4]` output (channels last), post-processed as
/// [`MastHead::forward`] does: `(pts3d [H·W·3], conf [H·W])`.
pub fn points_from_dpt(raw: &[f32]) -> (Vec<f32>, Vec<f32>) {
    let n = raw.len() / 4;
    let (mut pts3d, mut conf) = (Vec::with_capacity(3 * n), Vec::with_capacity(n));
    for px in raw.chunks_exact(4) {
        push_point(px, &mut pts3d, &mut conf);
    }
    (pts3d, conf)
}

/// One pixel's raw point channels (x, y, z, confidence) post-processed: the point scaled by
/// `expm1(‖p‖) / ‖p‖`, the confidence `1 + exp(·)`.
fn push_point(px: &[f32], pts3d: &mut Vec<f32>, conf: &mut Vec<f32>) {
    let xyz = &px[0..3];
    let d = (xyz[0] * xyz[0] + xyz[1] * xyz[1] + xyz[2] * xyz[2]).sqrt();
    let s = d.exp_m1() / d.max(1e-8);
    pts3d.extend(xyz.iter().map(|v| v * s));
    conf.push(1.0 + px[3].exp());
}

/// One pixel's raw local channels (`desc_dim` values, then the confidence's) post-processed.
fn push_descriptor(raw: &[f32], desc_dim: usize, desc: &mut Vec<f32>, desc_conf: &mut Vec<f32>) {
    let dv = &raw[..desc_dim];
    let norm = dv.iter().map(|v| v * v).sum::<f32>().sqrt();
    desc.extend(dv.iter().map(|v| v / norm));
    desc_conf.push(raw[desc_dim].exp());
}

/// GELU (erf form); on the CPU through [`crate::kernels`], since candle's runs on one thread with a
/// scalar `erf` (5.5 M values per head at the released size).
fn gelu_erf(x: &Tensor) -> candle_core::Result<Tensor> {
    if !matches!(x.device(), Device::Cpu) || x.dtype() != DType::F32 {
        return x.gelu_erf();
    }
    let mut values = x.flatten_all()?.to_vec1::<f32>()?;
    crate::kernels::gelu_erf_in_place(&mut values);
    Tensor::from_vec(values, x.shape(), x.device())
}

/// Post-processing of `[1, 4 + desc_dim + 1, H, W]` raw channels to channels-last outputs.
pub fn postprocess(pre: &Tensor, desc_dim: usize) -> Result<HeadOutput> {
    let (b, c, h, w) = pre.dims4()?;
    if b != 1 || c != 5 + desc_dim {
        return Err(HeadError::BadInput(format!(
            "raw head output [{b}, {c}, {h}, {w}], expected [1, {}, H, W]",
            5 + desc_dim
        )));
    }
    postprocess_channels_last(&pre.squeeze(0)?.permute((1, 2, 0))?, desc_dim)
}

/// Post-processing of `[H, W, 4 + desc_dim + 1]` raw channels.
fn postprocess_channels_last(pre: &Tensor, desc_dim: usize) -> Result<HeadOutput> {
    let (h, w, c) = pre.dims3()?;
    if c != 5 + desc_dim {
        return Err(HeadError::BadInput(format!(
            "raw head output has {c} channels, expected {}",
            5 + desc_dim
        )));
    }
    let raw = pre.flatten_all()?.to_vec1::<f32>()?;
    let n = h * w;
    let mut pts3d = Vec::with_capacity(3 * n);
    let mut conf = Vec::with_capacity(n);
    let mut desc = Vec::with_capacity(desc_dim * n);
    let mut desc_conf = Vec::with_capacity(n);
    for px in raw.chunks_exact(c) {
        push_point(px, &mut pts3d, &mut conf);
        push_descriptor(&px[4..], desc_dim, &mut desc, &mut desc_conf);
    }
    Ok(HeadOutput {
        height: h,
        width: w,
        desc_dim,
        pts3d,
        conf,
        desc,
        desc_conf,
    })
}
