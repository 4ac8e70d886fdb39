//! MASt3R's backbone on wgpu, built of [`crate::nn`]'s kernels, with the weights uploaded once.
//! [`GpuEncoder`]: patch embedding (the image's patches gathered on the CPU, their projection on
//! the device), the ViT blocks (pre-norm self-attention with RoPE2D, GELU MLP) and `enc_norm`;
//! its output is `mnav_matcher::EncodedView`, what the CPU encoder gives (held to the official
//! fixture's numbers in `tests/nn_parity.rs`). The decoders and heads are still to come.

use candle_core::{DType, Tensor};
use mnav_matcher::{EncodedView, Mast3rConfig, Mast3rWeights, Rope2d};

use crate::nn::{GpuNn, GpuTensor, Heads, Rope};
use crate::{GpuError, Result};

/// A `Linear` layer on the device: weight `[out, in]` (PyTorch's layout) and bias.
#[derive(Debug)]
struct GpuLinear {
    w: GpuTensor,
    b: GpuTensor,
    out: usize,
    inp: usize,
}

impl GpuLinear {
    fn load(nn: &GpuNn, weights: &Mast3rWeights, name: &str, inp: usize, out: usize) -> Result<Self> {
        Ok(Self {
            w: upload(nn, weights, &format!("{name}.weight"), &[out, inp])?,
            b: upload(nn, weights, &format!("{name}.bias"), &[out])?,
            out,
            inp,
        })
    }

    /// `y ← x·wᵀ + b` over `rows` rows, or `y += …` with `residual`.
    fn apply(&self, nn: &GpuNn, x: &GpuTensor, rows: usize, y: &GpuTensor, residual: bool) -> Result<()> {
        nn.linear(x, rows, &self.w, Some(&self.b), (self.out, self.inp), y, residual)
    }
}

#[derive(Debug)]
struct GpuNorm {
    w: GpuTensor,
    b: GpuTensor,
    eps: f32,
}

impl GpuNorm {
    fn load(nn: &GpuNn, weights: &Mast3rWeights, name: &str, dim: usize, eps: f64) -> Result<Self> {
        Ok(Self {
            w: upload(nn, weights, &format!("{name}.weight"), &[dim])?,
            b: upload(nn, weights, &format!("{name}.bias"), &[dim])?,
            eps: eps as f32,
        })
    }

    fn apply(&self, nn: &GpuNn, x: &GpuTensor, y: &GpuTensor) -> Result<()> {
        nn.layer_norm(x, &self.w, &self.b, self.eps, y)
    }
}

/// One pre-norm ViT block: `x += attn(norm1(x))`, `x += mlp(norm2(x))`.
#[derive(Debug)]
struct GpuEncoderBlock {
    norm1: GpuNorm,
    qkv: GpuLinear,
    proj: GpuLinear,
    norm2: GpuNorm,
    fc1: GpuLinear,
    fc2: GpuLinear,
}

/// Scratch of one forward, sized for `rows` tokens.
struct Scratch {
    normed: GpuTensor,
    qkv: GpuTensor,
    merged: GpuTensor,
    hidden: GpuTensor,
}

/// The encoder on the device.
#[derive(Debug)]
pub struct GpuEncoder<'a> {
    nn: &'a GpuNn,
    config: Mast3rConfig,
    patch: GpuLinear,
    blocks: Vec<GpuEncoderBlock>,
    norm: GpuNorm,
}

impl<'a> GpuEncoder<'a> {
    /// Uploads the encoder's weights (the checkpoint's names, `config`'s shapes).
    pub fn load(nn: &'a GpuNn, config: &Mast3rConfig, weights: &Mast3rWeights) -> Result<Self> {
        config.validate().map_err(matcher_error)?;
        let (e, p) = (config.enc_embed_dim, config.patch_size);
        let eps = config.layernorm_eps;
        let blocks = (0..config.enc_depth)
            .map(|i| {
                let b = format!("enc_blocks.{i}");
                Ok(GpuEncoderBlock {
                    norm1: GpuNorm::load(nn, weights, &format!("{b}.norm1"), e, eps)?,
                    qkv: GpuLinear::load(nn, weights, &format!("{b}.attn.qkv"), e, 3 * e)?,
                    proj: GpuLinear::load(nn, weights, &format!("{b}.attn.proj"), e, e)?,
                    norm2: GpuNorm::load(nn, weights, &format!("{b}.norm2"), e, eps)?,
                    fc1: GpuLinear::load(nn, weights, &format!("{b}.mlp.fc1"), e, config.enc_mlp_hidden())?,
                    fc2: GpuLinear::load(nn, weights, &format!("{b}.mlp.fc2"), config.enc_mlp_hidden(), e)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        // The patch convolution (stride = kernel) is a product over each patch's 3·p·p values.
        let patch_w = weights
            .get_with_shape("patch_embed.proj.weight", &[e, 3, p, p])
            .and_then(|t| Ok(t.reshape((e, 3 * p * p))?))
            .map_err(matcher_error)?;
        let patch = GpuLinear {
            w: nn.upload(&floats(&patch_w)?)?,
            b: upload(nn, weights, "patch_embed.proj.bias", &[e])?,
            out: e,
            inp: 3 * p * p,
        };
        Ok(Self {
            nn,
            config: config.clone(),
            patch,
            blocks,
            norm: GpuNorm::load(nn, weights, "enc_norm", e, eps)?,
        })
    }

    /// The encoder's output for `[B, 3, H, W]` normalised images (H and W multiples of the patch).
    pub fn encode(&self, img: &Tensor) -> Result<EncodedView> {
        let nn = self.nn;
        let (b, c, hh, ww) = img.dims4().map_err(candle_error)?;
        let p = self.config.patch_size;
        if c != 3 || hh == 0 || ww == 0 || !hh.is_multiple_of(p) || !ww.is_multiple_of(p) {
            return Err(GpuError::Input(format!(
                "image tensor must be [B, 3, H, W] with H and W non-zero multiples of {p}, got {:?}",
                img.dims()
            )));
        }
        let (gh, gw) = (hh / p, ww / p);
        let (n, e) = (gh * gw, self.config.enc_embed_dim);
        let rows = b * n;
        // Patches as rows (c, y, x within the patch), the order of the convolution's weights.
        let patches = img
            .to_dtype(DType::F32)
            .and_then(|t| t.reshape((b, 3, gh, p, gw, p)))
            .and_then(|t| t.permute((0, 2, 4, 1, 3, 5)))
            .and_then(|t| t.contiguous())
            .map_err(candle_error)?;
        let patches = nn.upload(&floats(&patches)?)?;
        let x = nn.zeros(rows * e)?;
        self.patch.apply(nn, &patches, rows, &x, false)?;
        let heads = self.config.enc_num_heads;
        let d = self.config.enc_head_dim();
        let rope = Rope2d::new(self.config.rope_base, self.config.rope_f0)
            .tables(
                &mnav_matcher::rope::grid_positions(gh, gw),
                d,
                &candle_core::Device::Cpu,
            )
            .map_err(matcher_error)?;
        let (cos, sin) = rope.rows();
        let (cos, sin) = (nn.upload(cos)?, nn.upload(sin)?);
        let rope = Rope { cos: &cos, sin: &sin };
        let scratch = Scratch {
            normed: nn.zeros(rows * e)?,
            qkv: nn.zeros(rows * 3 * e)?,
            merged: nn.zeros(rows * e)?,
            hidden: nn.zeros(rows * self.config.enc_mlp_hidden())?,
        };
        let scale = (1.0 / (d as f64).sqrt()) as f32;
        for block in &self.blocks {
            block.norm1.apply(nn, &x, &scratch.normed)?;
            block.qkv.apply(nn, &scratch.normed, rows, &scratch.qkv, false)?;
            let part = |offset| Heads {
                tensor: &scratch.qkv,
                stride: 3 * e,
                offset,
                tokens: n,
            };
            nn.attention(
                (part(0), rope),
                (part(e), rope),
                part(2 * e),
                (b, heads, d),
                scale,
                &scratch.merged,
            )?;
            block.proj.apply(nn, &scratch.merged, rows, &x, true)?;
            block.norm2.apply(nn, &x, &scratch.normed)?;
            block
                .fc1
                .apply(nn, &scratch.normed, rows, &scratch.hidden, false)?;
            nn.gelu(&scratch.hidden)?;
            block.fc2.apply(nn, &scratch.hidden, rows, &x, true)?;
        }
        self.norm.apply(nn, &x, &scratch.normed)?;
        let tokens = Tensor::from_vec(nn.read(&scratch.normed)?, (b, n, e), &candle_core::Device::Cpu)
            .map_err(candle_error)?;
        Ok(EncodedView {
            tokens,
            grid: (gh, gw),
        })
    }
}

fn upload(nn: &GpuNn, weights: &Mast3rWeights, name: &str, shape: &[usize]) -> Result<GpuTensor> {
    let t = weights.get_with_shape(name, shape).map_err(matcher_error)?;
    nn.upload(&floats(&t)?)
}

fn floats(t: &Tensor) -> Result<Vec<f32>> {
    t.to_dtype(DType::F32)
        .and_then(|t| t.flatten_all())
        .and_then(|t| t.to_vec1::<f32>())
        .map_err(candle_error)
}

fn matcher_error(e: mnav_matcher::MatcherError) -> GpuError {
    GpuError::Input(e.to_string())
}

fn candle_error(e: candle_core::Error) -> GpuError {
    GpuError::Input(e.to_string())
}
