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
use candle_nn::{Conv2d, Conv2dConfig, ConvTranspose2d, ConvTranspose2dConfig, Linear, Module, VarBuilder};

/// Errors of the heads.
#[derive(Debug, thiserror::Error)]
pub enum HeadError {
    /// A candle operation or weight lookup failed.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    /// The inputs do not match the configuration.
    #[error("bad head input: {0}")]
    BadInput(String),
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

/// `x + conv2(relu(conv1(relu(x))))`.
#[derive(Debug)]
struct ResidualUnit {
    conv1: Conv2d,
    conv2: Conv2d,
}

impl ResidualUnit {
    fn load(f: usize, vb: VarBuilder) -> Result<Self> {
        let cfg = Conv2dConfig {
            padding: 1,
            ..Default::default()
        };
        Ok(Self {
            conv1: candle_nn::conv2d(f, f, 3, cfg, vb.pp("conv1"))?,
            conv2: candle_nn::conv2d(f, f, 3, cfg, vb.pp("conv2"))?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.conv1.forward(&x.relu()?)?;
        let y = self.conv2.forward(&y.relu()?)?;
        Ok((y + x)?)
    }
}

/// DPT feature-fusion block.
#[derive(Debug)]
struct FusionBlock {
    /// Absent for `refinenet4` (its `resConfUnit1` is never used).
    res1: Option<ResidualUnit>,
    res2: ResidualUnit,
    out_conv: Conv2d,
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
            out_conv: candle_nn::conv2d(f, f, 1, Default::default(), vb.pp("out_conv"))?,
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
}

/// Interpolation matrix `[n_out, n_in]` of 1-D linear resampling with `align_corners=True`.
fn interp_matrix(n_in: usize, n_out: usize, dev: &Device) -> Result<Tensor> {
    if n_in == 0 {
        return Err(HeadError::BadInput("cannot upsample an empty axis".into()));
    }
    let mut m = vec![0f32; n_out * n_in];
    let scale = if n_out > 1 {
        (n_in as f32 - 1.0) / (n_out as f32 - 1.0)
    } else {
        0.0
    };
    for o in 0..n_out {
        let src = scale * o as f32;
        let i0 = (src.floor() as usize).min(n_in - 1);
        let i1 = (i0 + 1).min(n_in - 1);
        let l1 = src - i0 as f32;
        let l0 = 1.0 - l1;
        m[o * n_in + i0] += l0;
        m[o * n_in + i1] += l1;
    }
    Ok(Tensor::from_vec(m, (n_out, n_in), dev)?)
}

/// Bilinear ×2 upsampling of `[B, C, H, W]` with `align_corners=True`, as two matrix products.
pub fn upsample2_align_corners(x: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    let dev = x.device();
    let aw_t = interp_matrix(w, 2 * w, dev)?.t()?.contiguous()?; // [W, 2W]
    let ah = interp_matrix(h, 2 * h, dev)?; // [2H, H]
    let y = x.contiguous()?.broadcast_matmul(&aw_t)?; // [B, C, H, 2W]
    Ok(ah.broadcast_matmul(&y)?) // [B, C, 2H, 2W]
}

/// Second stage of `act_postprocess`.
#[derive(Debug)]
enum Resample {
    Up(ConvTranspose2d),
    None,
    Down(Conv2d),
}

/// The DPT adapter (`DPTOutputAdapter_fix`) with the pts3d+conf head.
#[derive(Debug)]
struct Dpt {
    act_conv: Vec<Conv2d>,
    act_resample: Vec<Resample>,
    layer_rn: Vec<Conv2d>,
    /// refinenet1..4.
    refinenet: Vec<FusionBlock>,
    head0: Conv2d,
    head2: Conv2d,
    head4: Conv2d,
}

/// Intermediate tensors of one DPT pass (all `[1, C, h, w]`), for parity tests.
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
            act_conv.push(candle_nn::conv2d(
                cfg.dim_tokens[i],
                d,
                1,
                Default::default(),
                api.pp("0"),
            )?);
            let r = match i {
                0 | 1 => {
                    let k = if i == 0 { 4 } else { 2 };
                    let c = ConvTranspose2dConfig {
                        stride: k,
                        ..Default::default()
                    };
                    Resample::Up(candle_nn::conv_transpose2d(d, d, k, c, api.pp("1"))?)
                }
                2 => Resample::None,
                _ => {
                    let c = Conv2dConfig {
                        padding: 1,
                        stride: 2,
                        ..Default::default()
                    };
                    Resample::Down(candle_nn::conv2d(d, d, 3, c, api.pp("1"))?)
                }
            };
            act_resample.push(r);
        }
        let sc = vb.pp("scratch");
        let p1 = Conv2dConfig {
            padding: 1,
            ..Default::default()
        };
        let mut layer_rn = Vec::with_capacity(4);
        for i in 0..4 {
            layer_rn.push(candle_nn::conv2d_no_bias(
                cfg.layer_dims[i],
                f,
                3,
                p1,
                sc.pp(format!("layer{}_rn", i + 1)),
            )?);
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
            head0: candle_nn::conv2d(f, f / 2, 3, p1, hv.pp("0"))?,
            head2: candle_nn::conv2d(f / 2, cfg.last_dim, 3, p1, hv.pp("2"))?,
            head4: candle_nn::conv2d(cfg.last_dim, 4, 1, Default::default(), hv.pp("4"))?,
        })
    }

    fn forward(&self, cfg: &HeadConfig, list: &[Tensor], grid: (usize, usize)) -> Result<DptIntermediates> {
        let (gh, gw) = grid;
        let mut act = Vec::with_capacity(4);
        let mut rn = Vec::with_capacity(4);
        for i in 0..4 {
            let t = list.get(cfg.hooks[i]).ok_or_else(|| {
                HeadError::BadInput(format!("hook {} beyond list of {}", cfg.hooks[i], list.len()))
            })?;
            let (b, n, c) = t.dims3()?;
            if b != 1 || n != gh * gw || c != cfg.dim_tokens[i] {
                return Err(HeadError::BadInput(format!(
                    "layer {} has shape [{b}, {n}, {c}], expected [1, {}, {}]",
                    cfg.hooks[i],
                    gh * gw,
                    cfg.dim_tokens[i]
                )));
            }
            // b (nh nw) c -> b c nh nw
            let x = t.transpose(1, 2)?.reshape((1, c, gh, gw))?.contiguous()?;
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
        let (_, _, h2, w2) = rn[2].dims4()?;
        let p4 = p4_full.narrow(2, 0, h2)?.narrow(3, 0, w2)?.contiguous()?;
        let p3 = self.refinenet[2].forward(&p4, Some(&rn[2]))?;
        let p2 = self.refinenet[1].forward(&p3, Some(&rn[1]))?;
        let p1 = self.refinenet[0].forward(&p2, Some(&rn[0]))?;
        let y = self.head0.forward(&p1)?;
        let y = upsample2_align_corners(&y)?;
        let y = self.head2.forward(&y)?.relu()?;
        let head = self.head4.forward(&y)?;
        Ok(DptIntermediates {
            act_postprocess: act,
            layer_rn: rn,
            refinenet4: p4_full,
            refinenet3: p3,
            refinenet2: p2,
            refinenet1: p1,
            head,
        })
    }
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
        })
    }

    /// Loads head `index` (1 or 2) from a safetensors buffer with the official names.
    pub fn from_safetensors_bytes(cfg: &HeadConfig, bytes: Vec<u8>, index: usize) -> Result<Self> {
        let vb = VarBuilder::from_buffered_safetensors(bytes, DType::F32, &Device::Cpu)?;
        Self::load(cfg, vb.pp(format!("downstream_head{index}")))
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
        let dpt = self.dpt.forward(cfg, list, grid)?;
        // Local features: cat(enc, dec) -> fc1 -> GELU(erf) -> fc2.
        let x = Tensor::cat(&[first, last], D::Minus1)?;
        let local = self.fc2.forward(&self.fc1.forward(&x)?.gelu_erf()?)?; // [1, N, 6400]
        let c_loc = cfg.desc_dim + 1;
        // Pixel shuffle: channel c·P² + i·P + j of token (y, x) -> channel c at (P·y+i, P·x+j).
        let shuffled = local
            .reshape((gh, gw, c_loc, p, p))?
            .permute((2, 0, 3, 1, 4))?
            .reshape((1, c_loc, gh * p, gw * p))?;
        let pre = Tensor::cat(&[&dpt.head, &shuffled], 1)?;
        let output = postprocess(&pre, cfg.desc_dim)?;
        Ok(HeadTrace {
            dpt,
            local_features: local,
            pre_postprocess: pre,
            output,
        })
    }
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
    let raw = pre
        .squeeze(0)?
        .permute((1, 2, 0))?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let n = h * w;
    let mut pts3d = Vec::with_capacity(3 * n);
    let mut conf = Vec::with_capacity(n);
    let mut desc = Vec::with_capacity(desc_dim * n);
    let mut desc_conf = Vec::with_capacity(n);
    for px in raw.chunks_exact(c) {
        let xyz = &px[0..3];
        let d = (xyz[0] * xyz[0] + xyz[1] * xyz[1] + xyz[2] * xyz[2]).sqrt();
        let s = d.exp_m1() / d.max(1e-8);
        pts3d.extend(xyz.iter().map(|v| v * s));
        conf.push(1.0 + px[3].exp());
        let dv = &px[4..4 + desc_dim];
        let norm = dv.iter().map(|v| v * v).sum::<f32>().sqrt();
        desc.extend(dv.iter().map(|v| v / norm));
        desc_conf.push(px[4 + desc_dim].exp());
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
