//! MASt3R's backbone on wgpu, built of [`crate::nn`]'s kernels, with the weights uploaded once.
//! [`GpuEncoder`]: patch embedding (the image's patches gathered on the CPU, their projection on
//! the device), the ViT blocks (pre-norm self-attention with RoPE2D, GELU MLP) and `enc_norm`;
//! its output is `mnav_matcher::EncodedView`, what the CPU encoder gives. [`GpuDecoder`]: the two
//! cross-attending decoders (`decoder_embed`, blocks of self-attention, cross-attention to the
//! other view and MLP, `dec_norm`), giving the heads' input lists as `mnav_matcher::ViewTokens`.
//! [`GpuLocalFeatures`]: a head's local-feature MLP, the descriptors matching reads (pixel shuffle
//! and normalisation on the CPU, `mnav_matcher::descriptors_from_local`). All are held to the
//! official fixture's numbers in `tests/nn_parity.rs`. [`GpuHead`]: a whole head, the DPT
//! (convolutions as implicit matrix products, transposed patch convolutions as products then depth
//! to space, ×2 bilinear upsampling, fusion blocks) beside the local features, post-processed on
//! the CPU as `mnav_matcher::MastHead` does.

use std::sync::Arc;

use candle_core::{DType, Tensor};
use mnav_matcher::{
    EncodedView, HeadConfig, HeadDescriptors, HeadOutput, Mast3rConfig, Mast3rWeights, Rope2d, ViewTokens,
};

use crate::nn::{GpuNn, GpuTensor, Heads, Rope, WeightStorage};
use crate::{GpuError, Result};

/// A `Linear` layer on the device: weight `[out, in]` (PyTorch's layout) and bias, in blocks of
/// output features where the whole weight exceeds one binding (the local-feature MLP's `fc2` of
/// 184 MB against lavapipe's 128 MiB).
#[derive(Debug)]
struct GpuLinear {
    /// (first output feature, weight rows, bias) of each block.
    blocks: Vec<(usize, GpuTensor, GpuTensor)>,
    out: usize,
    inp: usize,
}

impl GpuLinear {
    fn load(nn: &GpuNn, weights: &Mast3rWeights, name: &str, inp: usize, out: usize) -> Result<Self> {
        let w = weight_floats(weights, &format!("{name}.weight"), &[out, inp])?;
        let b = weight_floats(weights, &format!("{name}.bias"), &[out])?;
        Self::from_rows(nn, &w, &b, inp)
    }

    /// From a row-major `[out, inp]` weight and its bias.
    fn from_rows(nn: &GpuNn, w: &[f32], b: &[f32], inp: usize) -> Result<Self> {
        let out = b.len();
        let per = (nn.max_binding_floats() / inp.max(1)).clamp(1, out.max(1));
        let blocks = (0..out)
            .step_by(per)
            .map(|first| {
                let n = per.min(out - first);
                Ok((
                    first,
                    nn.upload_weights(&w[first * inp..(first + n) * inp])?,
                    nn.upload(&b[first..first + n])?,
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { blocks, out, inp })
    }

    /// `y ← x·wᵀ + b` over `rows` rows, or `y += …` with `residual`.
    fn apply(&self, nn: &GpuNn, x: &GpuTensor, rows: usize, y: &GpuTensor, residual: bool) -> Result<()> {
        for (first, w, b) in &self.blocks {
            nn.linear_columns(
                x,
                rows,
                w,
                Some(b),
                (b.len(), self.inp),
                (y, self.out, *first),
                residual,
            )?;
        }
        Ok(())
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

/// Self-attention with RoPE2D: `qkv` projection, attention read in place from its rows, `proj`.
#[derive(Debug)]
struct GpuSelfAttention {
    qkv: GpuLinear,
    proj: GpuLinear,
}

impl GpuSelfAttention {
    fn load(nn: &GpuNn, weights: &Mast3rWeights, name: &str, dim: usize) -> Result<Self> {
        Ok(Self {
            qkv: GpuLinear::load(nn, weights, &format!("{name}.qkv"), dim, 3 * dim)?,
            proj: GpuLinear::load(nn, weights, &format!("{name}.proj"), dim, dim)?,
        })
    }

    /// `x += proj(attention(x_normed))` for `batch` items of `tokens` tokens.
    fn add_into(
        &self,
        nn: &GpuNn,
        normed: &GpuTensor,
        tokens: Tokens<'_>,
        s: &Scratch,
        x: &GpuTensor,
    ) -> Result<()> {
        let c = self.proj.out;
        let rows = tokens.batch * tokens.count;
        self.qkv.apply(nn, normed, rows, &s.qkv, false)?;
        let part = |offset| Heads {
            tensor: &s.qkv,
            stride: 3 * c,
            offset,
            tokens: tokens.count,
        };
        nn.attention(
            (part(0), tokens.rope),
            (part(c), tokens.rope),
            part(2 * c),
            (tokens.batch, tokens.heads, c / tokens.heads),
            scale(c / tokens.heads),
            &s.merged,
        )?;
        self.proj.apply(nn, &s.merged, rows, x, true)
    }
}

/// `x += fc2(gelu(fc1(x_normed)))`.
#[derive(Debug)]
struct GpuMlp {
    fc1: GpuLinear,
    fc2: GpuLinear,
}

impl GpuMlp {
    fn load(nn: &GpuNn, weights: &Mast3rWeights, name: &str, dim: usize, hidden: usize) -> Result<Self> {
        Ok(Self {
            fc1: GpuLinear::load(nn, weights, &format!("{name}.fc1"), dim, hidden)?,
            fc2: GpuLinear::load(nn, weights, &format!("{name}.fc2"), hidden, dim)?,
        })
    }

    fn add_into(
        &self,
        nn: &GpuNn,
        normed: &GpuTensor,
        rows: usize,
        s: &Scratch,
        x: &GpuTensor,
    ) -> Result<()> {
        self.fc1.apply(nn, normed, rows, &s.hidden, false)?;
        nn.gelu(&s.hidden)?;
        self.fc2.apply(nn, &s.hidden, rows, x, true)
    }
}

/// Tokens of one view in a forward: batch items, tokens per item, heads and their RoPE tables.
#[derive(Clone, Copy)]
struct Tokens<'a> {
    batch: usize,
    count: usize,
    heads: usize,
    rope: Rope<'a>,
}

/// One pre-norm ViT block: `x += attn(norm1(x))`, `x += mlp(norm2(x))`.
#[derive(Debug)]
struct GpuEncoderBlock {
    norm1: GpuNorm,
    attn: GpuSelfAttention,
    norm2: GpuNorm,
    mlp: GpuMlp,
}

/// Scratch of one forward, sized for its rows.
struct Scratch {
    normed: GpuTensor,
    qkv: GpuTensor,
    merged: GpuTensor,
    hidden: GpuTensor,
}

impl Scratch {
    fn new(nn: &GpuNn, rows: usize, dim: usize, hidden: usize) -> Result<Self> {
        Ok(Self {
            normed: nn.zeros(rows * dim)?,
            qkv: nn.zeros(rows * 3 * dim)?,
            merged: nn.zeros(rows * dim)?,
            hidden: nn.zeros(rows * hidden)?,
        })
    }
}

/// RoPE2D tables of a token grid on the device.
struct GpuRope {
    cos: GpuTensor,
    sin: GpuTensor,
}

impl GpuRope {
    fn new(nn: &GpuNn, config: &Mast3rConfig, grid: (usize, usize), head_dim: usize) -> Result<Self> {
        let tables = Rope2d::new(config.rope_base, config.rope_f0)
            .tables(
                &mnav_matcher::rope::grid_positions(grid.0, grid.1),
                head_dim,
                &candle_core::Device::Cpu,
            )
            .map_err(matcher_error)?;
        let (cos, sin) = tables.rows();
        Ok(Self {
            cos: nn.upload(cos)?,
            sin: nn.upload(sin)?,
        })
    }

    fn get(&self) -> Rope<'_> {
        Rope {
            cos: &self.cos,
            sin: &self.sin,
        }
    }
}

fn scale(head_dim: usize) -> f32 {
    (1.0 / (head_dim as f64).sqrt()) as f32
}

/// The encoder on the device.
#[derive(Debug)]
pub struct GpuEncoder {
    nn: Arc<GpuNn>,
    config: Mast3rConfig,
    patch: GpuLinear,
    blocks: Vec<GpuEncoderBlock>,
    norm: GpuNorm,
}

impl GpuEncoder {
    /// Uploads the encoder's weights (the checkpoint's names, `config`'s shapes).
    pub fn load(nn: &Arc<GpuNn>, config: &Mast3rConfig, weights: &Mast3rWeights) -> Result<Self> {
        config.validate().map_err(matcher_error)?;
        let (e, p) = (config.enc_embed_dim, config.patch_size);
        let eps = config.layernorm_eps;
        let blocks = (0..config.enc_depth)
            .map(|i| {
                let b = format!("enc_blocks.{i}");
                Ok(GpuEncoderBlock {
                    norm1: GpuNorm::load(nn, weights, &format!("{b}.norm1"), e, eps)?,
                    attn: GpuSelfAttention::load(nn, weights, &format!("{b}.attn"), e)?,
                    norm2: GpuNorm::load(nn, weights, &format!("{b}.norm2"), e, eps)?,
                    mlp: GpuMlp::load(nn, weights, &format!("{b}.mlp"), e, config.enc_mlp_hidden())?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        // The patch convolution (stride = kernel) is a product over each patch's 3·p·p values.
        let patch_w = weights
            .get_with_shape("patch_embed.proj.weight", &[e, 3, p, p])
            .and_then(|t| Ok(t.reshape((e, 3 * p * p))?))
            .map_err(matcher_error)?;
        let patch_b = weight_floats(weights, "patch_embed.proj.bias", &[e])?;
        let patch = GpuLinear::from_rows(nn, &floats(&patch_w)?, &patch_b, 3 * p * p)?;
        Ok(Self {
            nn: nn.clone(),
            config: config.clone(),
            patch,
            blocks,
            norm: GpuNorm::load(nn, weights, "enc_norm", e, eps)?,
        })
    }

    /// The encoder's output for `[B, 3, H, W]` normalised images (H and W multiples of the patch).
    pub fn encode(&self, img: &Tensor) -> Result<EncodedView> {
        let nn = &*self.nn;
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
        let rope = GpuRope::new(nn, &self.config, (gh, gw), self.config.enc_head_dim())?;
        let tokens = Tokens {
            batch: b,
            count: n,
            heads: self.config.enc_num_heads,
            rope: rope.get(),
        };
        let scratch = Scratch::new(nn, rows, e, self.config.enc_mlp_hidden())?;
        for block in &self.blocks {
            block.norm1.apply(nn, &x, &scratch.normed)?;
            block.attn.add_into(nn, &scratch.normed, tokens, &scratch, &x)?;
            block.norm2.apply(nn, &x, &scratch.normed)?;
            block.mlp.add_into(nn, &scratch.normed, rows, &scratch, &x)?;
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

/// Cross-attention of a view's tokens to the other view's (normed) tokens, RoPE2D on both.
#[derive(Debug)]
struct GpuCrossAttention {
    projq: GpuLinear,
    projk: GpuLinear,
    projv: GpuLinear,
    proj: GpuLinear,
}

/// A decoder block: `x += attn(norm1(x))`, `x += cross(norm2(x), norm_y(y))`, `x += mlp(norm3(x))`.
#[derive(Debug)]
struct GpuDecoderBlock {
    norm1: GpuNorm,
    attn: GpuSelfAttention,
    norm2: GpuNorm,
    norm_y: GpuNorm,
    cross: GpuCrossAttention,
    norm3: GpuNorm,
    mlp: GpuMlp,
}

/// Scratch of one view in a decoder forward: the block's, and the cross-attention's (its keys and
/// values over the other view's rows).
struct CrossScratch {
    block: Scratch,
    q: GpuTensor,
    mem: GpuTensor,
    k: GpuTensor,
    v: GpuTensor,
}

impl GpuDecoderBlock {
    fn load(nn: &GpuNn, weights: &Mast3rWeights, name: &str, config: &Mast3rConfig) -> Result<Self> {
        let (dd, eps) = (config.dec_embed_dim, config.layernorm_eps);
        let norm = |n: &str| GpuNorm::load(nn, weights, &format!("{name}.{n}"), dd, eps);
        let lin = |n: &str| GpuLinear::load(nn, weights, &format!("{name}.cross_attn.{n}"), dd, dd);
        Ok(Self {
            norm1: norm("norm1")?,
            attn: GpuSelfAttention::load(nn, weights, &format!("{name}.attn"), dd)?,
            norm2: norm("norm2")?,
            norm_y: norm("norm_y")?,
            cross: GpuCrossAttention {
                projq: lin("projq")?,
                projk: lin("projk")?,
                projv: lin("projv")?,
                proj: lin("proj")?,
            },
            norm3: norm("norm3")?,
            mlp: GpuMlp::load(nn, weights, &format!("{name}.mlp"), dd, config.dec_mlp_hidden())?,
        })
    }

    /// The block on `x` (tokens `xt`), attending to `y` (tokens `yt`), in place.
    fn forward(
        &self,
        nn: &GpuNn,
        (x, xt): (&GpuTensor, Tokens<'_>),
        (y, yt): (&GpuTensor, Tokens<'_>),
        s: &CrossScratch,
    ) -> Result<()> {
        let (rows, y_rows) = (xt.batch * xt.count, yt.batch * yt.count);
        let c = self.cross.proj.out;
        self.norm1.apply(nn, x, &s.block.normed)?;
        self.attn.add_into(nn, &s.block.normed, xt, &s.block, x)?;
        self.norm_y.apply(nn, y, &s.mem)?;
        self.norm2.apply(nn, x, &s.block.normed)?;
        self.cross.projq.apply(nn, &s.block.normed, rows, &s.q, false)?;
        self.cross.projk.apply(nn, &s.mem, y_rows, &s.k, false)?;
        self.cross.projv.apply(nn, &s.mem, y_rows, &s.v, false)?;
        let heads = |tensor, tokens| Heads {
            tensor,
            stride: c,
            offset: 0,
            tokens,
        };
        nn.attention(
            (heads(&s.q, xt.count), xt.rope),
            (heads(&s.k, yt.count), yt.rope),
            heads(&s.v, yt.count),
            (xt.batch, xt.heads, c / xt.heads),
            scale(c / xt.heads),
            &s.block.merged,
        )?;
        self.cross.proj.apply(nn, &s.block.merged, rows, x, true)?;
        self.norm3.apply(nn, x, &s.block.normed)?;
        self.mlp.add_into(nn, &s.block.normed, rows, &s.block, x)
    }
}

/// The two decoders on the device.
#[derive(Debug)]
pub struct GpuDecoder {
    nn: Arc<GpuNn>,
    config: Mast3rConfig,
    embed: GpuLinear,
    blocks1: Vec<GpuDecoderBlock>,
    blocks2: Vec<GpuDecoderBlock>,
    norm: GpuNorm,
}

impl GpuDecoder {
    /// Uploads both decoders' weights.
    pub fn load(nn: &Arc<GpuNn>, config: &Mast3rConfig, weights: &Mast3rWeights) -> Result<Self> {
        config.validate().map_err(matcher_error)?;
        let blocks = |dec: &str| {
            (0..config.dec_depth)
                .map(|i| GpuDecoderBlock::load(nn, weights, &format!("{dec}.{i}"), config))
                .collect::<Result<Vec<_>>>()
        };
        Ok(Self {
            nn: nn.clone(),
            config: config.clone(),
            embed: GpuLinear::load(
                nn,
                weights,
                "decoder_embed",
                config.enc_embed_dim,
                config.dec_embed_dim,
            )?,
            blocks1: blocks("dec_blocks")?,
            blocks2: blocks("dec_blocks2")?,
            norm: GpuNorm::load(
                nn,
                weights,
                "dec_norm",
                config.dec_embed_dim,
                config.layernorm_eps,
            )?,
        })
    }

    /// Both decoders on two encoded views (the same batch size): the heads' input lists, as
    /// `mnav_matcher::Mast3rBackbone::decode` gives them.
    pub fn decode(&self, v1: &EncodedView, v2: &EncodedView) -> Result<(ViewTokens, ViewTokens)> {
        self.decode_keeping(v1, v2, [true, true])
    }

    /// [`Self::decode`] reading back only what the local features read: each list holds the
    /// encoder's tokens and the last (normed) decoder layer, not the layers between.
    pub fn decode_ends(&self, v1: &EncodedView, v2: &EncodedView) -> Result<(ViewTokens, ViewTokens)> {
        self.decode_keeping(v1, v2, [false, false])
    }

    /// [`Self::decode`] reading back every layer of the first view only (the second's list as in
    /// [`Self::decode_ends`]): what a head on the first view alone needs.
    pub fn decode_first(&self, v1: &EncodedView, v2: &EncodedView) -> Result<(ViewTokens, ViewTokens)> {
        self.decode_keeping(v1, v2, [true, false])
    }

    /// Decodes both views; `every_layer[i]`: whether view `i + 1`'s list holds every layer or only
    /// the encoder's tokens and the last layer.
    fn decode_keeping(
        &self,
        v1: &EncodedView,
        v2: &EncodedView,
        every_layer: [bool; 2],
    ) -> Result<(ViewTokens, ViewTokens)> {
        let nn = &*self.nn;
        let (b, n1, e) = v1.tokens.dims3().map_err(candle_error)?;
        let (b2, n2, e2) = v2.tokens.dims3().map_err(candle_error)?;
        if b != b2 || e != e2 || e != self.config.enc_embed_dim {
            return Err(GpuError::Input(format!(
                "both views need the same batch size and width {}: [{b}, {n1}, {e}] and [{b2}, {n2}, {e2}]",
                self.config.enc_embed_dim
            )));
        }
        let (dd, heads, hd) = (
            self.config.dec_embed_dim,
            self.config.dec_num_heads,
            self.config.dec_head_dim(),
        );
        let hidden = self.config.dec_mlp_hidden();
        let (rows1, rows2) = (b * n1, b * n2);
        let (r1, r2) = (
            GpuRope::new(nn, &self.config, v1.grid, hd)?,
            GpuRope::new(nn, &self.config, v2.grid, hd)?,
        );
        let t1 = Tokens {
            batch: b,
            count: n1,
            heads,
            rope: r1.get(),
        };
        let t2 = Tokens {
            batch: b,
            count: n2,
            heads,
            rope: r2.get(),
        };
        let scratch = |rows: usize, other: usize| -> Result<CrossScratch> {
            Ok(CrossScratch {
                block: Scratch::new(nn, rows, dd, hidden)?,
                q: nn.zeros(rows * dd)?,
                mem: nn.zeros(other * dd)?,
                k: nn.zeros(other * dd)?,
                v: nn.zeros(other * dd)?,
            })
        };
        let (s1, s2) = (scratch(rows1, rows2)?, scratch(rows2, rows1)?);
        let (f1, f2, next1) = (
            nn.zeros(rows1 * dd)?,
            nn.zeros(rows2 * dd)?,
            nn.zeros(rows1 * dd)?,
        );
        self.embed
            .apply(nn, &nn.upload(&floats(&v1.tokens)?)?, rows1, &f1, false)?;
        self.embed
            .apply(nn, &nn.upload(&floats(&v2.tokens)?)?, rows2, &f2, false)?;
        let cpu = candle_core::Device::Cpu;
        let tensor = |t: &GpuTensor, n: usize| -> Result<Tensor> {
            Tensor::from_vec(nn.read(t)?, (b, n, dd), &cpu).map_err(candle_error)
        };
        let (mut hidden1, mut hidden2) = (vec![v1.tokens.clone()], vec![v2.tokens.clone()]);
        for (blk1, blk2) in self.blocks1.iter().zip(&self.blocks2) {
            // Both views read the other's previous layer: view 1 is updated in a copy.
            nn.copy(&f1, &next1)?;
            blk1.forward(nn, (&next1, t1), (&f2, t2), &s1)?;
            blk2.forward(nn, (&f2, t2), (&f1, t1), &s2)?;
            nn.copy(&next1, &f1)?;
            // The last layer is read after dec_norm, below (dec_depth >= 1, validated).
            if every_layer[0] && hidden1.len() < self.blocks1.len() {
                hidden1.push(tensor(&f1, n1)?);
            }
            if every_layer[1] && hidden2.len() < self.blocks2.len() {
                hidden2.push(tensor(&f2, n2)?);
            }
        }
        self.norm.apply(nn, &f1, &s1.block.normed)?;
        self.norm.apply(nn, &f2, &s2.block.normed)?;
        hidden1.push(tensor(&s1.block.normed, n1)?);
        hidden2.push(tensor(&s2.block.normed, n2)?);
        let positions = |grid| mnav_matcher::backbone::positions_tensor(grid, &cpu).map_err(matcher_error);
        Ok((
            ViewTokens {
                hidden: hidden1,
                positions: positions(v1.grid)?,
                grid: v1.grid,
            },
            ViewTokens {
                hidden: hidden2,
                positions: positions(v2.grid)?,
                grid: v2.grid,
            },
        ))
    }
}

/// A head's local-feature MLP (`fc2(gelu(fc1(cat(enc, dec))))`) on the device; `fc1` is split by
/// its input columns so the encoder's and the last decoder layer's tokens need no concatenation.
#[derive(Debug)]
pub struct GpuLocalFeatures {
    nn: Arc<GpuNn>,
    config: HeadConfig,
    fc1_enc: GpuLinear,
    fc1_dec: GpuLinear,
    fc2: GpuLinear,
}

impl GpuLocalFeatures {
    /// Uploads head `index`'s (1 or 2) local-feature MLP.
    pub fn load(nn: &Arc<GpuNn>, config: &HeadConfig, weights: &Mast3rWeights, index: usize) -> Result<Self> {
        let name = format!("downstream_head{index}.head_local_features");
        let (e, dd, hidden) = (config.enc_dim, config.dec_dim, config.local_feat_hidden);
        let w = weights
            .get_with_shape(&format!("{name}.fc1.weight"), &[hidden, e + dd])
            .map_err(matcher_error)?;
        let columns = |from, count| -> Result<Vec<f32>> {
            let part = w
                .narrow(1, from, count)
                .and_then(|t| t.contiguous())
                .map_err(candle_error)?;
            floats(&part)
        };
        let bias = weight_floats(weights, &format!("{name}.fc1.bias"), &[hidden])?;
        Ok(Self {
            nn: nn.clone(),
            config: config.clone(),
            fc1_enc: GpuLinear::from_rows(nn, &columns(0, e)?, &bias, e)?,
            // Added to fc1_enc's output: no bias of its own.
            fc1_dec: GpuLinear::from_rows(nn, &columns(e, dd)?, &vec![0.0; hidden], dd)?,
            fc2: GpuLinear::load(
                nn,
                weights,
                &format!("{name}.fc2"),
                hidden,
                config.local_feat_out(),
            )?,
        })
    }

    /// The descriptors of batch item `item` of a view's head inputs.
    pub fn descriptors(&self, tokens: &ViewTokens, item: usize) -> Result<HeadDescriptors> {
        let nn = &*self.nn;
        let (Some(first), Some(last)) = (tokens.hidden.first(), tokens.hidden.last()) else {
            return Err(GpuError::Input("empty head input list".into()));
        };
        let rows = tokens.grid.0 * tokens.grid.1;
        let row = |t: &Tensor| -> Result<GpuTensor> {
            let t = t.narrow(0, item, 1).map_err(candle_error)?;
            nn.upload(&floats(&t)?)
        };
        let (enc, dec) = (row(first)?, row(last)?);
        let c = &self.config;
        let hidden = nn.zeros(rows * c.local_feat_hidden)?;
        self.fc1_enc.apply(nn, &enc, rows, &hidden, false)?;
        self.fc1_dec.apply(nn, &dec, rows, &hidden, true)?;
        nn.gelu(&hidden)?;
        let local = nn.zeros(rows * c.local_feat_out())?;
        self.fc2.apply(nn, &hidden, rows, &local, false)?;
        mnav_matcher::descriptors_from_local(&nn.read(&local)?, tokens.grid, c.patch_size, c.desc_dim)
            .map_err(|e| GpuError::Input(e.to_string()))
    }
}

/// A channels-last `[h, w, c]` feature map on the device.
struct Map {
    t: GpuTensor,
    h: usize,
    w: usize,
    c: usize,
}

impl Map {
    fn of(&self) -> (&GpuTensor, usize, usize, usize) {
        (&self.t, self.h, self.w, self.c)
    }

    /// The map upsampled ×2 (bilinear, aligned corners).
    fn upsampled(&self, nn: &GpuNn) -> Result<Map> {
        let up = Map {
            t: nn.zeros(4 * self.h * self.w * self.c)?,
            h: 2 * self.h,
            w: 2 * self.w,
            c: self.c,
        };
        nn.upsample2(self.of(), &up.t)?;
        Ok(up)
    }
}

/// A square convolution: weight `[c_out, k·k·c_in]`, the reduction in (ky, kx, c_in) order.
#[derive(Debug)]
struct GpuConv {
    w: GpuTensor,
    b: Option<GpuTensor>,
    c_in: usize,
    c_out: usize,
    k: usize,
    stride: usize,
    pad: usize,
}

impl GpuConv {
    fn load(
        nn: &GpuNn,
        weights: &Mast3rWeights,
        name: &str,
        (c_in, c_out, k): (usize, usize, usize),
        (stride, pad): (usize, usize),
        bias: bool,
    ) -> Result<Self> {
        let w = weights
            .get_with_shape(&format!("{name}.weight"), &[c_out, c_in, k, k])
            .and_then(|t| Ok(t.permute((0, 2, 3, 1))?.contiguous()?))
            .map_err(matcher_error)?;
        Ok(Self {
            w: nn.upload(&floats(&w)?)?,
            b: bias
                .then(|| upload(nn, weights, &format!("{name}.bias"), &[c_out]))
                .transpose()?,
            c_in,
            c_out,
            k,
            stride,
            pad,
        })
    }

    fn same3(
        nn: &GpuNn,
        weights: &Mast3rWeights,
        name: &str,
        (c_in, c_out): (usize, usize),
        bias: bool,
    ) -> Result<Self> {
        Self::load(nn, weights, name, (c_in, c_out, 3), (1, 1), bias)
    }

    fn one(nn: &GpuNn, weights: &Mast3rWeights, name: &str, (c_in, c_out): (usize, usize)) -> Result<Self> {
        Self::load(nn, weights, name, (c_in, c_out, 1), (1, 0), true)
    }

    fn apply(&self, nn: &GpuNn, x: &Map, relu_input: bool, residual: Option<&Map>) -> Result<Map> {
        let (h, w) = (
            (x.h + 2 * self.pad - self.k) / self.stride + 1,
            (x.w + 2 * self.pad - self.k) / self.stride + 1,
        );
        let t = nn.zeros(h * w * self.c_out)?;
        nn.conv2d(
            (&x.t, x.h, x.w, self.c_in),
            &self.w,
            self.b.as_ref(),
            (self.c_out, self.k, self.stride, self.pad),
            relu_input,
            residual.map(|r| &r.t),
            &t,
        )?;
        Ok(Map {
            t,
            h,
            w,
            c: self.c_out,
        })
    }
}

/// A transposed convolution whose stride is its kernel: one product to `[h·w, k·k·c_out]`, then
/// depth to space.
#[derive(Debug)]
struct GpuPatchUp {
    linear: GpuLinear,
    k: usize,
    c_out: usize,
}

impl GpuPatchUp {
    fn load(
        nn: &GpuNn,
        weights: &Mast3rWeights,
        name: &str,
        (c_in, c_out, k): (usize, usize, usize),
    ) -> Result<Self> {
        // [c_in, c_out, ky, kx] → rows (ky, kx, c_out) of c_in.
        let w = weights
            .get_with_shape(&format!("{name}.weight"), &[c_in, c_out, k, k])
            .and_then(|t| Ok(t.permute((2, 3, 1, 0))?.contiguous()?))
            .map_err(matcher_error)?;
        let b = weight_floats(weights, &format!("{name}.bias"), &[c_out])?;
        let repeated: Vec<f32> = (0..k * k).flat_map(|_| b.iter().copied()).collect();
        Ok(Self {
            linear: GpuLinear::from_rows(nn, &floats(&w)?, &repeated, c_in)?,
            k,
            c_out,
        })
    }

    fn apply(&self, nn: &GpuNn, x: &Map) -> Result<Map> {
        let wide = nn.zeros(x.h * x.w * self.linear.out)?;
        self.linear.apply(nn, &x.t, x.h * x.w, &wide, false)?;
        let (h, w) = (self.k * x.h, self.k * x.w);
        let t = nn.zeros(h * w * self.c_out)?;
        nn.depth_to_space((&wide, x.h, x.w, self.c_out), self.k, &t)?;
        Ok(Map {
            t,
            h,
            w,
            c: self.c_out,
        })
    }
}

/// `x + conv2(relu(conv1(relu(x))))`.
#[derive(Debug)]
struct GpuResidualUnit {
    conv1: GpuConv,
    conv2: GpuConv,
}

impl GpuResidualUnit {
    fn load(nn: &GpuNn, weights: &Mast3rWeights, name: &str, f: usize) -> Result<Self> {
        Ok(Self {
            conv1: GpuConv::same3(nn, weights, &format!("{name}.conv1"), (f, f), true)?,
            conv2: GpuConv::same3(nn, weights, &format!("{name}.conv2"), (f, f), true)?,
        })
    }

    fn apply(&self, nn: &GpuNn, x: &Map) -> Result<Map> {
        let y = self.conv1.apply(nn, x, true, None)?;
        self.conv2.apply(nn, &y, true, Some(x))
    }
}

/// A DPT fusion block: `out_conv(up2(res2(x + res1(skip))))` (`refinenet4` has no skip).
#[derive(Debug)]
struct GpuFusion {
    res1: Option<GpuResidualUnit>,
    res2: GpuResidualUnit,
    out_conv: GpuConv,
}

impl GpuFusion {
    fn apply(&self, nn: &GpuNn, x: &Map, skip: Option<&Map>) -> Result<Map> {
        let out = match (&self.res1, skip) {
            (Some(res1), Some(skip)) => {
                let sum = res1.apply(nn, skip)?;
                nn.add(&x.t, &sum.t)?;
                self.res2.apply(nn, &sum)?
            }
            _ => self.res2.apply(nn, x)?,
        };
        self.out_conv.apply(nn, &out.upsampled(nn)?, false, None)
    }
}

/// Second stage of `act_postprocess`.
#[derive(Debug)]
enum GpuResample {
    Up(GpuPatchUp),
    None,
    Down(GpuConv),
}

/// A whole MASt3R head on the device: the DPT (points and confidences) and the local features.
#[derive(Debug)]
pub struct GpuHead {
    nn: Arc<GpuNn>,
    config: HeadConfig,
    act_conv: Vec<GpuConv>,
    act_resample: Vec<GpuResample>,
    layer_rn: Vec<GpuConv>,
    /// refinenet1..4.
    refinenet: Vec<GpuFusion>,
    head0: GpuConv,
    head2: GpuConv,
    head4: GpuConv,
    local: GpuLocalFeatures,
}

impl GpuHead {
    /// Uploads head `index` (1 or 2).
    pub fn load(nn: &Arc<GpuNn>, cfg: &HeadConfig, weights: &Mast3rWeights, index: usize) -> Result<Self> {
        let dpt = format!("downstream_head{index}.dpt");
        let f = cfg.feature_dim;
        let mut act_conv = Vec::with_capacity(4);
        let mut act_resample = Vec::with_capacity(4);
        let mut layer_rn = Vec::with_capacity(4);
        for i in 0..4 {
            let (d, name) = (cfg.layer_dims[i], format!("{dpt}.act_postprocess.{i}"));
            act_conv.push(GpuConv::one(
                nn,
                weights,
                &format!("{name}.0"),
                (cfg.dim_tokens[i], d),
            )?);
            act_resample.push(match i {
                0 => GpuResample::Up(GpuPatchUp::load(nn, weights, &format!("{name}.1"), (d, d, 4))?),
                1 => GpuResample::Up(GpuPatchUp::load(nn, weights, &format!("{name}.1"), (d, d, 2))?),
                2 => GpuResample::None,
                _ => GpuResample::Down(GpuConv::load(
                    nn,
                    weights,
                    &format!("{name}.1"),
                    (d, d, 3),
                    (2, 1),
                    true,
                )?),
            });
            let rn = format!("{dpt}.scratch.layer{}_rn", i + 1);
            layer_rn.push(GpuConv::same3(nn, weights, &rn, (d, f), false)?);
        }
        let refinenet = (1..=4)
            .map(|i| {
                let name = format!("{dpt}.scratch.refinenet{i}");
                Ok(GpuFusion {
                    res1: (i != 4)
                        .then(|| GpuResidualUnit::load(nn, weights, &format!("{name}.resConfUnit1"), f))
                        .transpose()?,
                    res2: GpuResidualUnit::load(nn, weights, &format!("{name}.resConfUnit2"), f)?,
                    out_conv: GpuConv::one(nn, weights, &format!("{name}.out_conv"), (f, f))?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            nn: nn.clone(),
            config: cfg.clone(),
            act_conv,
            act_resample,
            layer_rn,
            refinenet,
            head0: GpuConv::same3(nn, weights, &format!("{dpt}.head.0"), (f, f / 2), true)?,
            head2: GpuConv::same3(nn, weights, &format!("{dpt}.head.2"), (f / 2, cfg.last_dim), true)?,
            head4: GpuConv::one(nn, weights, &format!("{dpt}.head.4"), (cfg.last_dim, 4))?,
            local: GpuLocalFeatures::load(nn, cfg, weights, index)?,
        })
    }

    /// The head's post-processed outputs for batch item `item` of a view's head inputs.
    pub fn forward(&self, tokens: &ViewTokens, item: usize) -> Result<HeadOutput> {
        let nn = &*self.nn;
        let cfg = &self.config;
        let (gh, gw) = tokens.grid;
        let mut rn = Vec::with_capacity(4);
        for i in 0..4 {
            let layer = tokens.hidden.get(cfg.hooks[i]).ok_or_else(|| {
                GpuError::Input(format!(
                    "hook {} beyond a list of {}",
                    cfg.hooks[i],
                    tokens.hidden.len()
                ))
            })?;
            let layer = layer.narrow(0, item, 1).map_err(candle_error)?;
            let x = Map {
                t: nn.upload(&floats(&layer)?)?,
                h: gh,
                w: gw,
                c: cfg.dim_tokens[i],
            };
            check_len_map(&x)?;
            let x = self.act_conv[i].apply(nn, &x, false, None)?;
            let x = match &self.act_resample[i] {
                GpuResample::Up(up) => up.apply(nn, &x)?,
                GpuResample::None => x,
                GpuResample::Down(conv) => conv.apply(nn, &x, false, None)?,
            };
            rn.push(self.layer_rn[i].apply(nn, &x, false, None)?);
        }
        let p4_full = self.refinenet[3].apply(nn, &rn[3], None)?;
        let p4 = Map {
            t: nn.zeros(rn[2].h * rn[2].w * p4_full.c)?,
            h: rn[2].h,
            w: rn[2].w,
            c: p4_full.c,
        };
        nn.crop(p4_full.of(), (p4.h, p4.w), &p4.t)?;
        let p3 = self.refinenet[2].apply(nn, &p4, Some(&rn[2]))?;
        let p2 = self.refinenet[1].apply(nn, &p3, Some(&rn[1]))?;
        let p1 = self.refinenet[0].apply(nn, &p2, Some(&rn[0]))?;
        let y = self.head0.apply(nn, &p1, false, None)?;
        let y = self.head2.apply(nn, &y.upsampled(nn)?, false, None)?;
        let raw = self.head4.apply(nn, &y, true, None)?;
        let (pts3d, conf) = mnav_matcher::points_from_dpt(&nn.read(&raw.t)?);
        let d = self.local.descriptors(tokens, item)?;
        if (d.height, d.width) != (raw.h, raw.w) {
            return Err(GpuError::Input(format!(
                "the DPT gave {}×{}, the local features {}×{}",
                raw.h, raw.w, d.height, d.width
            )));
        }
        Ok(HeadOutput {
            height: d.height,
            width: d.width,
            desc_dim: d.desc_dim,
            pts3d,
            conf,
            desc: d.desc,
            desc_conf: d.desc_conf,
        })
    }
}

/// Where MASt3R runs (`serve --mast3r-device`, `match --device`, `bench mast3r --device`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Mast3rDevice {
    /// candle's devices: `cpu`, or `cuda` / `cuda:N` in a build with the `cuda` feature.
    Candle(String),
    /// wgpu: `wgpu` on a real GPU (an error without one), `wgpu:software` on a software adapter
    /// such as lavapipe (tests; slower than the CPU path).
    Wgpu(crate::AdapterChoice),
    /// wgpu on a real GPU if there is one, else the CPU, saying why.
    Auto,
}

impl std::str::FromStr for Mast3rDevice {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "auto" => Ok(Self::Auto),
            "wgpu" => Ok(Self::Wgpu(crate::AdapterChoice::Auto)),
            "wgpu:software" => Ok(Self::Wgpu(crate::AdapterChoice::Software)),
            "cpu" | "cuda" => Ok(Self::Candle(s.into())),
            _ if s
                .strip_prefix("cuda:")
                .is_some_and(|n| n.parse::<usize>().is_ok()) =>
            {
                Ok(Self::Candle(s.into()))
            }
            _ => Err(format!(
                "unknown MASt3R device {s:?} (expected auto, cpu, cuda, cuda:N, wgpu or wgpu:software)"
            )),
        }
    }
}

impl Mast3rDevice {
    /// The candle device the network's weights load on (the CPU unless candle runs it).
    pub fn candle_name(&self) -> &str {
        match self {
            Self::Candle(name) => name,
            Self::Wgpu(_) | Self::Auto => "cpu",
        }
    }

    /// The network on the GPU this choice asks for, from the loaded weights: `None` for candle's
    /// devices, and for `auto` without a real GPU (logged with the reason).
    pub fn accelerate(
        &self,
        config: &Mast3rConfig,
        weights: &Mast3rWeights,
    ) -> Result<Option<Arc<GpuMast3r>>> {
        let choice = match self {
            Self::Candle(_) => return Ok(None),
            Self::Wgpu(choice) => *choice,
            Self::Auto => crate::AdapterChoice::Auto,
        };
        let built = crate::GpuCompute::new(choice).and_then(|gpu| {
            let storage = WeightStorage::best_for(&gpu);
            GpuMast3r::load(Arc::new(gpu), config, weights, storage)
        });
        match (built, self) {
            (Ok(model), _) => Ok(Some(Arc::new(model))),
            (Err(e), Self::Auto) => {
                tracing::warn!("MASt3R on the CPU ({e})");
                Ok(None)
            }
            (Err(e), _) => Err(e),
        }
    }
}

/// The whole network on the device (weights uploaded once): the loop's work as a
/// `mnav_matcher::Mast3rBackend`, and the whole forward of a pair ([`Self::infer`]).
#[derive(Debug)]
pub struct GpuMast3r {
    encoder: GpuEncoder,
    decoder: GpuDecoder,
    head1: GpuHead,
    head2: GpuHead,
    adapter: String,
}

impl GpuMast3r {
    /// Uploads the network in `config`'s shapes from `weights` to `gpu`, the linear layers'
    /// weights stored as `storage` says.
    pub fn load(
        gpu: Arc<crate::GpuCompute>,
        config: &Mast3rConfig,
        weights: &Mast3rWeights,
        storage: WeightStorage,
    ) -> Result<Self> {
        let adapter = format!("{}, {} weights", gpu.adapter(), storage.name());
        let nn = Arc::new(GpuNn::with_weights(gpu, storage)?);
        let head = HeadConfig::for_network(config);
        Ok(Self {
            encoder: GpuEncoder::load(&nn, config, weights)?,
            decoder: GpuDecoder::load(&nn, config, weights)?,
            head1: GpuHead::load(&nn, &head, weights, 1)?,
            head2: GpuHead::load(&nn, &head, weights, 2)?,
            adapter,
        })
    }

    /// model(img1, img2) for `[1, 3, H, W]` normalised images, as `mnav_matcher::Mast3r::infer`.
    pub fn infer(&self, img1: &Tensor, img2: &Tensor) -> Result<mnav_matcher::PairOutput> {
        let (e1, e2) = (self.encoder.encode(img1)?, self.encoder.encode(img2)?);
        let (v1, v2) = self.decoder.decode(&e1, &e2)?;
        Ok(mnav_matcher::PairOutput {
            view1: self.head1.forward(&v1, 0)?,
            view2: self.head2.forward(&v2, 0)?,
        })
    }

    /// How the linear layers' weights are stored.
    pub fn weight_storage(&self) -> WeightStorage {
        self.encoder.nn.weight_storage()
    }

    /// The encoder alone.
    pub fn encoder(&self) -> &GpuEncoder {
        &self.encoder
    }

    /// The decoders alone.
    pub fn decoder(&self) -> &GpuDecoder {
        &self.decoder
    }

    /// Head 1 or 2.
    pub fn head(&self, index: usize) -> Option<&GpuHead> {
        match index {
            1 => Some(&self.head1),
            2 => Some(&self.head2),
            _ => None,
        }
    }
}

impl mnav_matcher::Mast3rBackend for GpuMast3r {
    fn describe(&self) -> String {
        format!("wgpu: {}", self.adapter)
    }

    fn encode(&self, image: &Tensor) -> std::result::Result<EncodedView, mnav_matcher::MatcherError> {
        self.encoder.encode(image).map_err(gpu_failed)
    }

    fn self_geometry(
        &self,
        view: &EncodedView,
    ) -> std::result::Result<HeadOutput, mnav_matcher::MatcherError> {
        // Head 1 reads view 1's layers only: view 2's are not read back.
        let (v1, _) = self.decoder.decode_first(view, view).map_err(gpu_failed)?;
        self.head1.forward(&v1, 0).map_err(gpu_failed)
    }

    fn pair_descriptors(
        &self,
        query: &EncodedView,
        others: &[&EncodedView],
    ) -> std::result::Result<Vec<[HeadDescriptors; 2]>, mnav_matcher::MatcherError> {
        let Some((queries, references)) = mnav_matcher::batch_pairs(query, others)? else {
            return Ok(Vec::new());
        };
        let (v1, v2) = self
            .decoder
            .decode_ends(&queries, &references)
            .map_err(gpu_failed)?;
        (0..others.len())
            .map(|b| {
                Ok([
                    self.head1.local.descriptors(&v1, b).map_err(gpu_failed)?,
                    self.head2.local.descriptors(&v2, b).map_err(gpu_failed)?,
                ])
            })
            .collect()
    }
}

fn gpu_failed(e: GpuError) -> mnav_matcher::MatcherError {
    mnav_matcher::MatcherError::Config(format!("MASt3R on the GPU: {e}"))
}

fn check_len_map(m: &Map) -> Result<()> {
    if m.t.len() == m.h * m.w * m.c {
        Ok(())
    } else {
        Err(GpuError::Input(format!(
            "a {}×{}×{} map of {} floats",
            m.h,
            m.w,
            m.c,
            m.t.len()
        )))
    }
}

fn upload(nn: &GpuNn, weights: &Mast3rWeights, name: &str, shape: &[usize]) -> Result<GpuTensor> {
    nn.upload(&weight_floats(weights, name, shape)?)
}

/// A checkpoint tensor of `shape` as f32 values.
fn weight_floats(weights: &Mast3rWeights, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
    floats(&weights.get_with_shape(name, shape).map_err(matcher_error)?)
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
