//! MASt3R backbone: patch embedding, ViT encoder with RoPE2D, and the two cross-attending decoders.
//!
//! Order of operations follows `shared/fixtures/mast3r-tiny/README.md` §3.1–3.5:
//!
//! 1. `patch_embed.proj`: Conv2d(3→E, k=s=patch) with bias, tokens row-major, integer (y, x) positions.
//! 2. `enc_blocks.N`: `x += attn.proj(MHA(RoPE(qkv(norm1(x)))))`, `x += mlp.fc2(GELU_erf(mlp.fc1(norm2(x))))`;
//!    then `enc_norm`. Two images of the same shape are encoded as one batch, others separately.
//! 3. `decoder_embed` (E→Dd) on both views.
//! 4. For each layer i, from the previous layer's tokens of both views:
//!    view 1 ← `dec_blocks.i`(view 1, view 2), view 2 ← `dec_blocks2.i`(view 2, view 1). A block:
//!    `x += attn(norm1(x))` (self, RoPE on own positions);
//!    `x += cross_attn(norm2(x), norm_y(other))` (projq/projk/projv/proj, RoPE on q with own and on k
//!    with the other view's positions); `x += mlp(norm3(x))`.
//! 5. `dec_norm` (shared) on the last layer only.
//!
//! Tensor names read (all with weight and bias unless noted): `patch_embed.proj`,
//! `enc_blocks.N.{norm1, attn.qkv, attn.proj, norm2, mlp.fc1, mlp.fc2}`, `enc_norm`, `decoder_embed`,
//! `dec_blocks.N` and `dec_blocks2.N`.`{norm1, attn.qkv, attn.proj, norm2, norm_y,
//! cross_attn.projq, cross_attn.projk, cross_attn.projv, cross_attn.proj, norm3, mlp.fc1, mlp.fc2}`,
//! `dec_norm`. `mask_token` and the heads (`downstream_head{1,2}.*`) are not read here.
//!
//! All computation is f32. On the CPU the blocks run on [`crate::kernels`] (matrix products on
//! strided views, element-wise work in place and in parallel); on other devices, and with
//! [`Mast3rBackbone::with_candle_ops`], on candle's tensor operations. Both follow the same order of
//! operations and are compared in the parity tests.

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor};

use crate::config::Mast3rConfig;
use crate::kernels::{self, HeadsIn, MatMut, MatRef, Threads, with_floats};
use crate::rope::{Rope2d, RopeTables, grid_positions};
use crate::weights::{Mast3rWeights, MatcherError, Result};

/// Backbone outputs of one view.
#[derive(Debug, Clone)]
pub struct ViewTokens {
    /// Head input list, `dec_depth + 1` entries: `[enc_norm output [B,N,E], decoder layer 1 [B,N,Dd],
    /// …, decoder layer D after dec_norm [B,N,Dd]]`.
    pub hidden: Vec<Tensor>,
    /// Token `(y, x)` patch coordinates, row-major, `[N, 2]` i64.
    pub positions: Tensor,
    /// Token grid `(h, w)` = `(H / patch, W / patch)`.
    pub grid: (usize, usize),
}

/// Encoder output of one view (after `enc_norm`).
#[derive(Debug, Clone)]
pub struct EncodedView {
    /// `[B, N, E]` tokens after `enc_norm`.
    pub tokens: Tensor,
    /// Token grid `(h, w)`.
    pub grid: (usize, usize),
}

impl EncodedView {
    /// The encoding as safetensors bytes (`tokens` in f16, `grid` as two u32): what a map stores
    /// per frame so a localiser need not run the encoder on it again. Half the bytes of f32; the
    /// rounding (a relative 2⁻¹¹) is below what the decoders' layer norms keep apart.
    pub fn to_f16_safetensors(&self) -> Result<Vec<u8>> {
        let tokens = self.tokens.to_dtype(DType::F16)?;
        let grid = Tensor::new(&[self.grid.0 as u32, self.grid.1 as u32], &Device::Cpu)?;
        safetensors::serialize([("grid", &grid), ("tokens", &tokens)], None)
            .map_err(|e| MatcherError::Config(format!("encoding not serialised: {e}")))
    }

    /// Reads [`Self::to_f16_safetensors`]' bytes back, the tokens in f32 on `device`.
    pub fn from_safetensors(bytes: &[u8], device: &Device) -> Result<Self> {
        let tensors = candle_core::safetensors::load_buffer(bytes, device)?;
        let bad = |what: &str| MatcherError::Config(format!("not a stored encoding: {what}"));
        let grid = tensors
            .get("grid")
            .ok_or_else(|| bad("no grid"))?
            .to_vec1::<u32>()?;
        let tokens = tensors
            .get("tokens")
            .ok_or_else(|| bad("no tokens"))?
            .to_dtype(DType::F32)?;
        let [h, w] = grid[..] else {
            return Err(bad("a grid of two sizes"));
        };
        let (h, w) = (h as usize, w as usize);
        match tokens.dims() {
            [1, n, _] if *n == h * w => Ok(Self { tokens, grid: (h, w) }),
            dims => Err(bad(&format!("tokens {dims:?} for a {h} × {w} grid"))),
        }
    }
}

/// Named intermediate tensors, keyed like `intermediates_pair1_fwd12.safetensors`.
pub type Trace = BTreeMap<String, Tensor>;

/// Token rows of one CPU forward: `batch` items of `tokens` rows each, `[batch·tokens, dim]`.
#[derive(Debug, Clone, Copy)]
struct Rows {
    batch: usize,
    tokens: usize,
}

impl Rows {
    fn count(self) -> usize {
        self.batch * self.tokens
    }
}

#[derive(Debug, Clone)]
struct Linear {
    /// `[out, in]` as the checkpoint stores it (its storage shared with the loaded weights, not a
    /// transposed copy: a copy doubled the network's memory while the weights were held); the
    /// products read it through a transposed view.
    w: Tensor,
    b: Tensor,
}

impl Linear {
    fn load(w: &Mast3rWeights, name: &str, in_dim: usize, out_dim: usize) -> Result<Self> {
        let weight = w.get_with_shape(&format!("{name}.weight"), &[out_dim, in_dim])?;
        let b = w.get_with_shape(&format!("{name}.bias"), &[out_dim])?;
        Ok(Self {
            w: weight.contiguous()?,
            b,
        })
    }

    /// `x` is `[..., in]`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let in_dim = dims.last().copied().unwrap_or(0);
        let rows = x.elem_count() / in_dim.max(1);
        let y = x
            .contiguous()?
            .reshape((rows, in_dim))?
            .matmul(&self.w.t()?)?
            .broadcast_add(&self.b)?;
        let mut out_dims = dims;
        if let Some(l) = out_dims.last_mut() {
            *l = self.b.dims()[0];
        }
        Ok(y.reshape(out_dims)?)
    }

    /// `dst ← dst + x·W + b` for `rows` rows of `x` (`[rows, in]`) into `dst` (`[rows, out]`).
    fn add_into(&self, x: &[f32], rows: usize, dst: &mut [f32]) -> Result<()> {
        let (out_dim, in_dim) = self.w.dims2()?;
        with_floats(&self.b, |b| {
            kernels::add_bias_rows(dst, b);
            Ok(())
        })?;
        with_floats(&self.w, |w| {
            kernels::matmul(
                MatMut::row_major(dst, rows, out_dim)?,
                MatRef::row_major(x, rows, in_dim)?,
                MatRef::row_major(w, out_dim, in_dim)?.t(),
                true,
                Threads::All,
            )
        })
    }

    /// `x·W + b` for `rows` rows of `x` (`[rows, in]`), as a new `[rows, out]` buffer.
    fn apply(&self, x: &[f32], rows: usize) -> Result<Vec<f32>> {
        let out_dim = self.b.dims1()?;
        let mut out = vec![0f32; rows * out_dim];
        self.add_into(x, rows, &mut out)?;
        Ok(out)
    }
}

#[derive(Debug, Clone)]
struct LayerNorm {
    w: Tensor,
    b: Tensor,
    eps: f32,
}

impl LayerNorm {
    fn load(w: &Mast3rWeights, name: &str, dim: usize, eps: f64) -> Result<Self> {
        Ok(Self {
            w: w.get_with_shape(&format!("{name}.weight"), &[dim])?,
            b: w.get_with_shape(&format!("{name}.bias"), &[dim])?,
            eps: eps as f32,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(candle_nn::ops::layer_norm(
            &x.contiguous()?,
            &self.w,
            &self.b,
            self.eps,
        )?)
    }

    /// Layer norm of row-major rows of `x` into `out` (same length).
    fn apply_into(&self, x: &[f32], out: &mut [f32]) -> Result<()> {
        with_floats(&self.w, |w| {
            with_floats(&self.b, |b| kernels::layer_norm(x, w, b, self.eps, out))
        })
    }

    fn apply(&self, x: &[f32]) -> Result<Vec<f32>> {
        let mut out = vec![0f32; x.len()];
        self.apply_into(x, &mut out)?;
        Ok(out)
    }
}

#[derive(Debug, Clone)]
struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    fn load(w: &Mast3rWeights, name: &str, dim: usize, hidden: usize) -> Result<Self> {
        Ok(Self {
            fc1: Linear::load(w, &format!("{name}.fc1"), dim, hidden)?,
            fc2: Linear::load(w, &format!("{name}.fc2"), hidden, dim)?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.fc1.forward(x)?.gelu_erf()?)
    }

    /// `dst ← dst + mlp(x)` on CPU rows.
    fn add_into(&self, x: &[f32], rows: usize, dst: &mut [f32]) -> Result<()> {
        let mut hidden = self.fc1.apply(x, rows)?;
        kernels::gelu_erf_in_place(&mut hidden);
        self.fc2.add_into(&hidden, rows, dst)
    }
}

/// `[B, N, C]` → `[B, heads, N, d]`, contiguous.
fn split_heads(x: &Tensor, heads: usize) -> Result<Tensor> {
    let (b, n, c) = x.dims3()?;
    Ok(x.reshape((b, n, heads, c / heads))?
        .transpose(1, 2)?
        .contiguous()?)
}

/// Logits of one block of heads stay under this many floats (16 MiB). The allocator maps larger
/// blocks fresh from the kernel on every call, and faulting in their zeroed pages cost more than the
/// attention arithmetic on this machine (all heads of the batched encoder at once: 75 MB a layer).
const ATTENTION_BLOCK_FLOATS: usize = 4 << 20;

/// softmax(q·kᵀ/sqrt(d))·v over `[B, heads, N, d]`, merged back to `[B, Nq, C]`, a block of heads
/// at a time.
fn attention(q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
    let (b, heads, nq, d) = q.dims4()?;
    let nk = k.dim(2)?;
    // Scaling q rather than the logits touches N·d values instead of N²; for the released head
    // widths the scale is a power of two, so the result is the same.
    let q = (q * (1.0 / (d as f64).sqrt()))?.contiguous()?;
    let kt = k.t()?.contiguous()?;
    let v = v.contiguous()?;
    let per_block = (ATTENTION_BLOCK_FLOATS / (nq * nk).max(1)).clamp(1, heads.max(1));
    let mut batches = Vec::with_capacity(b);
    for bi in 0..b {
        let mut blocks = Vec::with_capacity(heads.div_ceil(per_block));
        for h0 in (0..heads).step_by(per_block) {
            let n = per_block.min(heads - h0);
            let pick = |t: &Tensor| t.narrow(0, bi, 1)?.narrow(1, h0, n);
            let logits = pick(&q)?.matmul(&pick(&kt)?)?;
            let probs = candle_nn::ops::softmax_last_dim(&logits)?;
            blocks.push(probs.matmul(&pick(&v)?)?);
        }
        batches.push(Tensor::cat(&blocks, 1)?);
    }
    let out = Tensor::cat(&batches, 0)?;
    Ok(out.transpose(1, 2)?.reshape((b, nq, heads * d))?)
}

#[derive(Debug, Clone)]
struct SelfAttention {
    qkv: Linear,
    proj: Linear,
    heads: usize,
}

impl SelfAttention {
    fn load(w: &Mast3rWeights, name: &str, dim: usize, heads: usize) -> Result<Self> {
        Ok(Self {
            qkv: Linear::load(w, &format!("{name}.qkv"), dim, 3 * dim)?,
            proj: Linear::load(w, &format!("{name}.proj"), dim, dim)?,
            heads,
        })
    }

    fn forward(&self, x: &Tensor, rope: &Rope2d, tables: &RopeTables) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        let d = c / self.heads;
        // [B, N, 3, heads, d] -> [3, B, heads, N, d]
        let qkv = self
            .qkv
            .forward(x)?
            .reshape((b, n, 3, self.heads, d))?
            .permute((2, 0, 3, 1, 4))?
            .contiguous()?;
        let q = rope.apply(&qkv.get(0)?, tables)?;
        let k = rope.apply(&qkv.get(1)?, tables)?;
        let v = qkv.get(2)?;
        self.proj.forward(&attention(&q, &k, &v)?)
    }

    /// `dst ← dst + attn(x)` on CPU rows: q, k and v stay side by side in the qkv rows and are
    /// rotated in place (q also scaled, as [`attention`] does).
    fn add_into(&self, x: &[f32], rows: Rows, tables: &RopeTables, dst: &mut [f32]) -> Result<()> {
        let c = self.proj.b.dims1()?;
        let d = c / self.heads;
        let mut qkv = self.qkv.apply(x, rows.count())?;
        let (cos, sin) = tables.rows();
        let scale = (1.0 / (d as f64).sqrt()) as f32;
        kernels::rope_in_place(&mut qkv, 3 * c, 0, self.heads, d, rows.tokens, cos, sin, scale)?;
        kernels::rope_in_place(&mut qkv, 3 * c, c, self.heads, d, rows.tokens, cos, sin, 1.0)?;
        let part = |offset| HeadsIn {
            data: &qkv,
            row_stride: 3 * c,
            offset,
            tokens: rows.tokens,
        };
        let merged = kernels::attention(part(0), part(c), part(2 * c), rows.batch, self.heads, d)?;
        self.proj.add_into(&merged, rows.count(), dst)
    }
}

#[derive(Debug, Clone)]
struct CrossAttention {
    projq: Linear,
    projk: Linear,
    projv: Linear,
    proj: Linear,
    heads: usize,
}

impl CrossAttention {
    fn load(w: &Mast3rWeights, name: &str, dim: usize, heads: usize) -> Result<Self> {
        Ok(Self {
            projq: Linear::load(w, &format!("{name}.projq"), dim, dim)?,
            projk: Linear::load(w, &format!("{name}.projk"), dim, dim)?,
            projv: Linear::load(w, &format!("{name}.projv"), dim, dim)?,
            proj: Linear::load(w, &format!("{name}.proj"), dim, dim)?,
            heads,
        })
    }

    fn forward(
        &self,
        query: &Tensor,
        mem: &Tensor,
        rope: &Rope2d,
        q_tables: &RopeTables,
        k_tables: &RopeTables,
    ) -> Result<Tensor> {
        let q = split_heads(&self.projq.forward(query)?, self.heads)?;
        let k = split_heads(&self.projk.forward(mem)?, self.heads)?;
        let v = split_heads(&self.projv.forward(mem)?, self.heads)?;
        let q = rope.apply(&q, q_tables)?;
        let k = rope.apply(&k, k_tables)?;
        self.proj.forward(&attention(&q, &k, &v)?)
    }

    /// `dst ← dst + cross_attn(query, mem)` on CPU rows (`query` has `q_rows`, `mem` `k_rows`).
    #[allow(clippy::too_many_arguments)]
    fn add_into(
        &self,
        query: &[f32],
        q_rows: Rows,
        mem: &[f32],
        k_rows: Rows,
        q_tables: &RopeTables,
        k_tables: &RopeTables,
        dst: &mut [f32],
    ) -> Result<()> {
        let c = self.proj.b.dims1()?;
        let d = c / self.heads;
        let scale = (1.0 / (d as f64).sqrt()) as f32;
        let mut q = self.projq.apply(query, q_rows.count())?;
        let mut k = self.projk.apply(mem, k_rows.count())?;
        let v = self.projv.apply(mem, k_rows.count())?;
        let (qc, qs) = q_tables.rows();
        let (kc, ks) = k_tables.rows();
        kernels::rope_in_place(&mut q, c, 0, self.heads, d, q_rows.tokens, qc, qs, scale)?;
        kernels::rope_in_place(&mut k, c, 0, self.heads, d, k_rows.tokens, kc, ks, 1.0)?;
        let heads = |data, tokens| HeadsIn {
            data,
            row_stride: c,
            offset: 0,
            tokens,
        };
        let merged = kernels::attention(
            heads(&q, q_rows.tokens),
            heads(&k, k_rows.tokens),
            heads(&v, k_rows.tokens),
            q_rows.batch,
            self.heads,
            d,
        )?;
        self.proj.add_into(&merged, q_rows.count(), dst)
    }
}

#[derive(Debug, Clone)]
struct EncoderBlock {
    norm1: LayerNorm,
    attn: SelfAttention,
    norm2: LayerNorm,
    mlp: Mlp,
}

impl EncoderBlock {
    fn load(w: &Mast3rWeights, name: &str, cfg: &Mast3rConfig) -> Result<Self> {
        let dim = cfg.enc_embed_dim;
        let eps = cfg.layernorm_eps;
        Ok(Self {
            norm1: LayerNorm::load(w, &format!("{name}.norm1"), dim, eps)?,
            attn: SelfAttention::load(w, &format!("{name}.attn"), dim, cfg.enc_num_heads)?,
            norm2: LayerNorm::load(w, &format!("{name}.norm2"), dim, eps)?,
            mlp: Mlp::load(w, &format!("{name}.mlp"), dim, cfg.enc_mlp_hidden())?,
        })
    }

    fn forward(&self, x: &Tensor, rope: &Rope2d, tables: &RopeTables) -> Result<Tensor> {
        let x = (x + self.attn.forward(&self.norm1.forward(x)?, rope, tables)?)?;
        let x = (&x + self.mlp.forward(&self.norm2.forward(&x)?)?)?;
        Ok(x)
    }

    /// The block in place on CPU rows; `normed` is scratch of the same length as `x`.
    fn forward_cpu(&self, x: &mut [f32], rows: Rows, tables: &RopeTables, normed: &mut [f32]) -> Result<()> {
        self.norm1.apply_into(x, normed)?;
        self.attn.add_into(normed, rows, tables, x)?;
        self.norm2.apply_into(x, normed)?;
        self.mlp.add_into(normed, rows.count(), x)
    }
}

#[derive(Debug, Clone)]
struct DecoderBlock {
    norm1: LayerNorm,
    attn: SelfAttention,
    norm2: LayerNorm,
    norm_y: LayerNorm,
    cross_attn: CrossAttention,
    norm3: LayerNorm,
    mlp: Mlp,
}

impl DecoderBlock {
    fn load(w: &Mast3rWeights, name: &str, cfg: &Mast3rConfig) -> Result<Self> {
        let dim = cfg.dec_embed_dim;
        let eps = cfg.layernorm_eps;
        let heads = cfg.dec_num_heads;
        Ok(Self {
            norm1: LayerNorm::load(w, &format!("{name}.norm1"), dim, eps)?,
            attn: SelfAttention::load(w, &format!("{name}.attn"), dim, heads)?,
            norm2: LayerNorm::load(w, &format!("{name}.norm2"), dim, eps)?,
            norm_y: LayerNorm::load(w, &format!("{name}.norm_y"), dim, eps)?,
            cross_attn: CrossAttention::load(w, &format!("{name}.cross_attn"), dim, heads)?,
            norm3: LayerNorm::load(w, &format!("{name}.norm3"), dim, eps)?,
            mlp: Mlp::load(w, &format!("{name}.mlp"), dim, cfg.dec_mlp_hidden())?,
        })
    }

    fn forward(
        &self,
        x: &Tensor,
        y: &Tensor,
        rope: &Rope2d,
        x_tables: &RopeTables,
        y_tables: &RopeTables,
    ) -> Result<Tensor> {
        let x = (x + self.attn.forward(&self.norm1.forward(x)?, rope, x_tables)?)?;
        let mem = self.norm_y.forward(y)?;
        let x = (&x
            + self
                .cross_attn
                .forward(&self.norm2.forward(&x)?, &mem, rope, x_tables, y_tables)?)?;
        let x = (&x + self.mlp.forward(&self.norm3.forward(&x)?)?)?;
        Ok(x)
    }

    /// The block in place on CPU rows of `x`, attending to `y` (the other view's previous layer).
    fn forward_cpu(
        &self,
        x: &mut [f32],
        y: &[f32],
        rows: Rows,
        x_tables: &RopeTables,
        y_tables: &RopeTables,
    ) -> Result<()> {
        let mut normed = self.norm1.apply(x)?;
        self.attn.add_into(&normed, rows, x_tables, x)?;
        let mem = self.norm_y.apply(y)?;
        self.norm2.apply_into(x, &mut normed)?;
        let y_rows = Rows {
            batch: rows.batch,
            tokens: y_tables.len(),
        };
        self.cross_attn
            .add_into(&normed, rows, &mem, y_rows, x_tables, y_tables, x)?;
        self.norm3.apply_into(x, &mut normed)?;
        self.mlp.add_into(&normed, rows.count(), x)
    }
}

/// The MASt3R backbone (encoder + both decoders), weights in f32.
#[derive(Debug, Clone)]
pub struct Mast3rBackbone {
    config: Mast3rConfig,
    device: Device,
    rope: Rope2d,
    /// `[E, 3·p·p]`ᵀ = `[3·p·p, E]`.
    patch_w_t: Tensor,
    patch_b: Tensor,
    enc_blocks: Vec<EncoderBlock>,
    enc_norm: LayerNorm,
    decoder_embed: Linear,
    dec_blocks: Vec<DecoderBlock>,
    dec_blocks2: Vec<DecoderBlock>,
    dec_norm: LayerNorm,
    /// Blocks on [`crate::kernels`] (CPU only) rather than candle's tensor operations.
    cpu_kernels: bool,
}

impl Mast3rBackbone {
    /// Builds the backbone from official tensor names, checking every shape against `config`.
    pub fn load(config: &Mast3rConfig, weights: &Mast3rWeights) -> Result<Self> {
        config.validate()?;
        let e = config.enc_embed_dim;
        let p = config.patch_size;
        let patch_w = weights.get_with_shape("patch_embed.proj.weight", &[e, 3, p, p])?;
        let patch_b = weights.get_with_shape("patch_embed.proj.bias", &[e])?;
        let enc_blocks = (0..config.enc_depth)
            .map(|i| EncoderBlock::load(weights, &format!("enc_blocks.{i}"), config))
            .collect::<Result<Vec<_>>>()?;
        let dec_blocks = (0..config.dec_depth)
            .map(|i| DecoderBlock::load(weights, &format!("dec_blocks.{i}"), config))
            .collect::<Result<Vec<_>>>()?;
        let dec_blocks2 = (0..config.dec_depth)
            .map(|i| DecoderBlock::load(weights, &format!("dec_blocks2.{i}"), config))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            config: config.clone(),
            device: weights.device().clone(),
            rope: Rope2d::new(config.rope_base, config.rope_f0),
            patch_w_t: patch_w.reshape((e, 3 * p * p))?.t()?.contiguous()?,
            patch_b,
            enc_blocks,
            enc_norm: LayerNorm::load(weights, "enc_norm", e, config.layernorm_eps)?,
            decoder_embed: Linear::load(weights, "decoder_embed", e, config.dec_embed_dim)?,
            dec_blocks,
            dec_blocks2,
            dec_norm: LayerNorm::load(weights, "dec_norm", config.dec_embed_dim, config.layernorm_eps)?,
            cpu_kernels: matches!(weights.device(), Device::Cpu),
        })
    }

    /// The same backbone computing with candle's tensor operations on every device (the path
    /// non-CPU devices take), so tests can compare it with the CPU kernels.
    pub fn with_candle_ops(mut self) -> Self {
        self.cpu_kernels = false;
        self
    }

    /// Loads a checkpoint file (`.pth` or `.safetensors`, see [`Mast3rWeights::load`]) and builds the
    /// backbone from it.
    pub fn from_checkpoint(
        config: &Mast3rConfig,
        path: impl AsRef<std::path::Path>,
        device: &Device,
    ) -> Result<Self> {
        Self::load(config, &Mast3rWeights::load(path, device)?)
    }

    /// Every tensor the backbone reads, with the shape `config` implies, in load order.
    pub fn expected_tensors(config: &Mast3rConfig) -> Vec<(String, Vec<usize>)> {
        let e = config.enc_embed_dim;
        let dd = config.dec_embed_dim;
        let p = config.patch_size;
        let mut v: Vec<(String, Vec<usize>)> = vec![
            ("patch_embed.proj.weight".into(), vec![e, 3, p, p]),
            ("patch_embed.proj.bias".into(), vec![e]),
        ];
        let lin = |v: &mut Vec<(String, Vec<usize>)>, name: String, i: usize, o: usize| {
            v.push((format!("{name}.weight"), vec![o, i]));
            v.push((format!("{name}.bias"), vec![o]));
        };
        let norm = |v: &mut Vec<(String, Vec<usize>)>, name: String, d: usize| {
            v.push((format!("{name}.weight"), vec![d]));
            v.push((format!("{name}.bias"), vec![d]));
        };
        for i in 0..config.enc_depth {
            let b = format!("enc_blocks.{i}");
            norm(&mut v, format!("{b}.norm1"), e);
            lin(&mut v, format!("{b}.attn.qkv"), e, 3 * e);
            lin(&mut v, format!("{b}.attn.proj"), e, e);
            norm(&mut v, format!("{b}.norm2"), e);
            lin(&mut v, format!("{b}.mlp.fc1"), e, config.enc_mlp_hidden());
            lin(&mut v, format!("{b}.mlp.fc2"), config.enc_mlp_hidden(), e);
        }
        for dec in ["dec_blocks", "dec_blocks2"] {
            for i in 0..config.dec_depth {
                let b = format!("{dec}.{i}");
                norm(&mut v, format!("{b}.norm1"), dd);
                lin(&mut v, format!("{b}.attn.qkv"), dd, 3 * dd);
                lin(&mut v, format!("{b}.attn.proj"), dd, dd);
                norm(&mut v, format!("{b}.norm2"), dd);
                norm(&mut v, format!("{b}.norm_y"), dd);
                for proj in ["projq", "projk", "projv", "proj"] {
                    lin(&mut v, format!("{b}.cross_attn.{proj}"), dd, dd);
                }
                norm(&mut v, format!("{b}.norm3"), dd);
                lin(&mut v, format!("{b}.mlp.fc1"), dd, config.dec_mlp_hidden());
                lin(&mut v, format!("{b}.mlp.fc2"), config.dec_mlp_hidden(), dd);
            }
        }
        norm(&mut v, "enc_norm".into(), e);
        lin(&mut v, "decoder_embed".into(), e, dd);
        norm(&mut v, "dec_norm".into(), dd);
        v
    }

    /// The configuration the backbone was built with.
    pub fn config(&self) -> &Mast3rConfig {
        &self.config
    }

    /// Device of the weights.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Patch embedding of `[B, 3, H, W]` images (H, W multiples of the patch size):
    /// returns `[B, N, E]` tokens (row-major) and the grid `(h, w)`.
    pub fn patch_embed(&self, img: &Tensor) -> Result<(Tensor, (usize, usize))> {
        let (b, c, hh, ww) = img.dims4()?;
        let p = self.config.patch_size;
        if c != 3 || !hh.is_multiple_of(p) || !ww.is_multiple_of(p) || hh == 0 || ww == 0 {
            return Err(MatcherError::Config(format!(
                "image tensor must be [B, 3, H, W] with H and W non-zero multiples of {p}, got {:?}",
                img.dims()
            )));
        }
        let (h, w) = (hh / p, ww / p);
        let patches = img
            .to_dtype(DType::F32)?
            .reshape((b, 3, h, p, w, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .contiguous()?
            .reshape((b * h * w, 3 * p * p))?;
        let tokens = patches
            .matmul(&self.patch_w_t)?
            .broadcast_add(&self.patch_b)?
            .reshape((b, h * w, self.config.enc_embed_dim))?;
        Ok((tokens, (h, w)))
    }

    /// Runs the encoder (patch embed, blocks, `enc_norm`) on `[B, 3, H, W]` images.
    pub fn encode(&self, img: &Tensor) -> Result<EncodedView> {
        self.encode_traced(img, None)
    }

    fn encode_traced(&self, img: &Tensor, mut trace: Option<&mut Trace>) -> Result<EncodedView> {
        let (mut x, grid) = self.patch_embed(img)?;
        let positions = grid_positions(grid.0, grid.1);
        let tables = self
            .rope
            .tables(&positions, self.config.enc_head_dim(), &self.device)?;
        if let Some(t) = trace.as_deref_mut() {
            t.insert("patch_embed".into(), x.clone());
            t.insert("patch_embed.pos".into(), positions_tensor(grid, &self.device)?);
        }
        if self.cpu_kernels {
            return self.encode_cpu(&x, grid, &tables, trace);
        }
        for (i, blk) in self.enc_blocks.iter().enumerate() {
            x = blk.forward(&x, &self.rope, &tables)?;
            if let Some(t) = trace.as_deref_mut() {
                t.insert(format!("enc_blocks.{i}"), x.clone());
            }
        }
        let tokens = self.enc_norm.forward(&x)?;
        if let Some(t) = trace {
            t.insert("enc_norm".into(), tokens.clone());
        }
        Ok(EncodedView { tokens, grid })
    }

    fn encode_cpu(
        &self,
        tokens: &Tensor,
        grid: (usize, usize),
        tables: &RopeTables,
        mut trace: Option<&mut Trace>,
    ) -> Result<EncodedView> {
        let (b, n, e) = tokens.dims3()?;
        let rows = Rows { batch: b, tokens: n };
        let mut x = tokens.flatten_all()?.to_vec1::<f32>()?;
        let mut normed = vec![0f32; x.len()];
        for (i, blk) in self.enc_blocks.iter().enumerate() {
            blk.forward_cpu(&mut x, rows, tables, &mut normed)?;
            if let Some(t) = trace.as_deref_mut() {
                t.insert(
                    format!("enc_blocks.{i}"),
                    Tensor::from_slice(&x, (b, n, e), &self.device)?,
                );
            }
        }
        self.enc_norm.apply_into(&x, &mut normed)?;
        let tokens = Tensor::from_vec(normed, (b, n, e), &self.device)?;
        if let Some(t) = trace {
            t.insert("enc_norm".into(), tokens.clone());
        }
        Ok(EncodedView { tokens, grid })
    }

    /// Runs both decoders on two encoded views (same batch size B) and returns the head input lists.
    pub fn decode(&self, v1: &EncodedView, v2: &EncodedView) -> Result<(ViewTokens, ViewTokens)> {
        self.decode_traced(v1, v2, None)
    }

    fn decode_traced(
        &self,
        v1: &EncodedView,
        v2: &EncodedView,
        mut trace: Option<&mut Trace>,
    ) -> Result<(ViewTokens, ViewTokens)> {
        let b1 = v1.tokens.dim(0)?;
        let b2 = v2.tokens.dim(0)?;
        if b1 != b2 {
            return Err(MatcherError::Config(format!(
                "both views need the same batch size, got {b1} and {b2}"
            )));
        }
        let hd = self.config.dec_head_dim();
        let t1 = self
            .rope
            .tables(&grid_positions(v1.grid.0, v1.grid.1), hd, &self.device)?;
        let t2 = self
            .rope
            .tables(&grid_positions(v2.grid.0, v2.grid.1), hd, &self.device)?;
        let mut hidden1 = vec![v1.tokens.clone()];
        let mut hidden2 = vec![v2.tokens.clone()];
        let (last1, last2) = if self.cpu_kernels {
            self.decode_cpu(
                v1,
                v2,
                (&t1, &t2),
                (&mut hidden1, &mut hidden2),
                trace.as_deref_mut(),
            )?
        } else {
            let mut f1 = self.decoder_embed.forward(&v1.tokens)?;
            let mut f2 = self.decoder_embed.forward(&v2.tokens)?;
            if let Some(t) = trace.as_deref_mut() {
                t.insert("decoder_embed.view1".into(), f1.clone());
                t.insert("decoder_embed.view2".into(), f2.clone());
            }
            for (i, (blk1, blk2)) in self.dec_blocks.iter().zip(&self.dec_blocks2).enumerate() {
                let n1 = blk1.forward(&f1, &f2, &self.rope, &t1, &t2)?;
                let n2 = blk2.forward(&f2, &f1, &self.rope, &t2, &t1)?;
                f1 = n1;
                f2 = n2;
                if let Some(t) = trace.as_deref_mut() {
                    t.insert(format!("dec_blocks.{i}"), f1.clone());
                    t.insert(format!("dec_blocks2.{i}"), f2.clone());
                }
                hidden1.push(f1.clone());
                hidden2.push(f2.clone());
            }
            (self.dec_norm.forward(&f1)?, self.dec_norm.forward(&f2)?)
        };
        if let Some(t) = trace {
            t.insert("dec_norm.view1".into(), last1.clone());
            t.insert("dec_norm.view2".into(), last2.clone());
        }
        // dec_depth >= 1 (validated), so the last entries are decoder layers.
        if let (Some(l1), Some(l2)) = (hidden1.last_mut(), hidden2.last_mut()) {
            *l1 = last1;
            *l2 = last2;
        }
        Ok((
            ViewTokens {
                hidden: hidden1,
                positions: positions_tensor(v1.grid, &self.device)?,
                grid: v1.grid,
            },
            ViewTokens {
                hidden: hidden2,
                positions: positions_tensor(v2.grid, &self.device)?,
                grid: v2.grid,
            },
        ))
    }

    /// The decoders on CPU rows; pushes each layer's output of both views onto the hidden lists
    /// and returns the last layers after `dec_norm`.
    fn decode_cpu(
        &self,
        v1: &EncodedView,
        v2: &EncodedView,
        (t1, t2): (&RopeTables, &RopeTables),
        (hidden1, hidden2): (&mut Vec<Tensor>, &mut Vec<Tensor>),
        mut trace: Option<&mut Trace>,
    ) -> Result<(Tensor, Tensor)> {
        let (b, n1, _) = v1.tokens.dims3()?;
        let n2 = v2.tokens.dim(1)?;
        let dd = self.config.dec_embed_dim;
        let rows1 = Rows { batch: b, tokens: n1 };
        let rows2 = Rows { batch: b, tokens: n2 };
        let tensor = |x: &[f32], n: usize| Tensor::from_slice(x, (b, n, dd), &self.device);
        let mut f1 = self
            .decoder_embed
            .apply(&v1.tokens.flatten_all()?.to_vec1::<f32>()?, rows1.count())?;
        let mut f2 = self
            .decoder_embed
            .apply(&v2.tokens.flatten_all()?.to_vec1::<f32>()?, rows2.count())?;
        if let Some(t) = trace.as_deref_mut() {
            t.insert("decoder_embed.view1".into(), tensor(&f1, n1)?);
            t.insert("decoder_embed.view2".into(), tensor(&f2, n2)?);
        }
        for (i, (blk1, blk2)) in self.dec_blocks.iter().zip(&self.dec_blocks2).enumerate() {
            // Both views read the other's previous layer: view 1 is updated in a copy.
            let mut next1 = f1.clone();
            blk1.forward_cpu(&mut next1, &f2, rows1, t1, t2)?;
            blk2.forward_cpu(&mut f2, &f1, rows2, t2, t1)?;
            f1 = next1;
            let (l1, l2) = (tensor(&f1, n1)?, tensor(&f2, n2)?);
            if let Some(t) = trace.as_deref_mut() {
                t.insert(format!("dec_blocks.{i}"), l1.clone());
                t.insert(format!("dec_blocks2.{i}"), l2.clone());
            }
            hidden1.push(l1);
            hidden2.push(l2);
        }
        Ok((
            tensor(&self.dec_norm.apply(&f1)?, n1)?,
            tensor(&self.dec_norm.apply(&f2)?, n2)?,
        ))
    }

    /// Full backbone on a pair of `[B, 3, H, W]` images (the two views may differ in shape).
    pub fn forward(&self, img1: &Tensor, img2: &Tensor) -> Result<(ViewTokens, ViewTokens)> {
        self.forward_traced(img1, img2, None)
    }

    /// Like [`Self::forward`], also recording intermediates into `trace` under the names of
    /// `intermediates_pair1_fwd12.safetensors` (`patch_embed`, `patch_embed.pos`,
    /// `enc_blocks.i`, `enc_norm`, `decoder_embed.view{1,2}`, `dec_blocks.i`, `dec_blocks2.i`,
    /// `dec_norm.view{1,2}`). When both images share a shape they are encoded as one batch and the
    /// encoder entries are `[2B, N, E]` (view 1 first); otherwise the encoder entries get a
    /// `.view1` / `.view2` suffix.
    pub fn forward_traced(
        &self,
        img1: &Tensor,
        img2: &Tensor,
        mut trace: Option<&mut Trace>,
    ) -> Result<(ViewTokens, ViewTokens)> {
        let (e1, e2) = if img1.dims() == img2.dims() {
            let b = img1.dim(0)?;
            let both = Tensor::cat(&[img1, img2], 0)?;
            let enc = self.encode_traced(&both, trace.as_deref_mut())?;
            let e1 = EncodedView {
                tokens: enc.tokens.narrow(0, 0, b)?,
                grid: enc.grid,
            };
            let e2 = EncodedView {
                tokens: enc.tokens.narrow(0, b, b)?,
                grid: enc.grid,
            };
            (e1, e2)
        } else {
            let mut t1 = Trace::new();
            let mut t2 = Trace::new();
            let want = trace.is_some();
            let e1 = self.encode_traced(img1, want.then_some(&mut t1))?;
            let e2 = self.encode_traced(img2, want.then_some(&mut t2))?;
            if let Some(t) = trace.as_deref_mut() {
                for (k, v) in t1 {
                    t.insert(format!("{k}.view1"), v);
                }
                for (k, v) in t2 {
                    t.insert(format!("{k}.view2"), v);
                }
            }
            (e1, e2)
        };
        self.decode_traced(&e1, &e2, trace)
    }
}

/// `[N, 2]` i64 row-major `(y, x)` positions of a grid ([`ViewTokens::positions`]).
pub fn positions_tensor(grid: (usize, usize), device: &Device) -> Result<Tensor> {
    let flat: Vec<i64> = grid_positions(grid.0, grid.1)
        .into_iter()
        .flat_map(|(y, x)| [y as i64, x as i64])
        .collect();
    Ok(Tensor::from_vec(flat, (grid.0 * grid.1, 2), device)?)
}
