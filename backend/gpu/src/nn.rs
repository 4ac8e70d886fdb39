//! The transformer's building blocks as WGSL compute (`shaders/nn/`), the first layer of MASt3R on
//! wgpu (issue 25): tensors resident on the device ([`GpuTensor`]), and the kernels MASt3R's
//! encoder and decoders are made of — [`GpuNn::linear`] (tiled matrix product in workgroup memory,
//! PyTorch's `Linear` layout, bias and residual folded in), [`GpuNn::layer_norm`],
//! [`GpuNn::gelu`] (erf form) and [`GpuNn::attention`] (RoPE2D fused into reading q and k,
//! flash-style: no score matrix). All in f32; each is held to `mnav_matcher::kernels` on the
//! software adapter (`tests/nn_parity.rs`).
//!
//! Each call records its dispatch and submits it: the queue runs them in order, and nothing is
//! read back until [`GpuNn::read`].

use std::sync::Arc;

use wgpu::util::DeviceExt;

use crate::{GpuCompute, GpuError, Result};

/// Largest head dimension [`GpuNn::attention`] holds per invocation.
pub const MAX_HEAD_DIM: usize = 64;
/// What a tensor's buffer is used for: bound by kernels, copied to read-back and between tensors.
const TENSOR_USAGE: wgpu::BufferUsages = wgpu::BufferUsages::STORAGE
    .union(wgpu::BufferUsages::COPY_SRC)
    .union(wgpu::BufferUsages::COPY_DST);
/// Storage buffers the attention kernel binds.
const ATTENTION_BUFFERS: u32 = 8;
/// Workgroups per dispatch row (the WebGPU minimum of the per-dimension limit).
const MAX_GROUPS_X: u32 = 65_535;

/// Values on the device: f32, or f16 for weights ([`GpuNn::upload_weights`]).
#[derive(Debug)]
pub struct GpuTensor {
    buffer: wgpu::Buffer,
    /// Elements.
    len: usize,
    f16: bool,
}

impl GpuTensor {
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// One operand of [`GpuNn::attention`]: heads side by side in the rows of a tensor, head `h` of
/// token `t` of batch item `b` at `(b·tokens + t)·stride + offset + h·head_dim`.
#[derive(Debug, Clone, Copy)]
pub struct Heads<'a> {
    pub tensor: &'a GpuTensor,
    /// Floats per token row.
    pub stride: usize,
    /// Start of head 0 within a row.
    pub offset: usize,
    /// Tokens per batch item.
    pub tokens: usize,
}

/// RoPE2D tables of the tokens' positions, `[tokens, head_dim]` each
/// (`mnav_matcher::RopeTables::rows`).
#[derive(Debug, Clone, Copy)]
pub struct Rope<'a> {
    pub cos: &'a GpuTensor,
    pub sin: &'a GpuTensor,
}

/// How [`GpuNn::upload_weights`] stores weights.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum WeightStorage {
    /// f32: the CPU path's numbers up to summation order.
    #[default]
    F32,
    /// f16 (half the memory and the weight traffic; `shader-f16` devices), read into f32
    /// arithmetic: each weight rounded to 11 significant bits.
    F16,
}

impl WeightStorage {
    /// f16 on a real GPU with `shader-f16`, f32 elsewhere (a software adapter keeps the CPU
    /// path's tolerances).
    pub fn best_for(gpu: &GpuCompute) -> Self {
        if gpu.has_f16() && !gpu.adapter().software {
            Self::F16
        } else {
            Self::F32
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::F16 => "f16",
        }
    }
}

/// The kernels on one device.
pub struct GpuNn {
    gpu: Arc<GpuCompute>,
    weights: WeightStorage,
    linear: wgpu::ComputePipeline,
    /// The matrix product over f16 weights, where the device has `shader-f16`.
    linear_f16: Option<wgpu::ComputePipeline>,
    layer_norm: wgpu::ComputePipeline,
    gelu: wgpu::ComputePipeline,
    attention: wgpu::ComputePipeline,
    conv: wgpu::ComputePipeline,
    maps: wgpu::ComputePipeline,
    /// Bound where an optional operand is absent.
    empty: wgpu::Buffer,
}

impl std::fmt::Debug for GpuNn {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuNn")
            .field("adapter", self.gpu.adapter())
            .finish_non_exhaustive()
    }
}

impl GpuNn {
    /// Builds the pipelines on `gpu`, weights stored in f32.
    pub fn new(gpu: Arc<GpuCompute>) -> Result<Self> {
        Self::with_weights(gpu, WeightStorage::F32)
    }

    /// [`Self::new`] storing weights as `weights` says (f16 needs `shader-f16`).
    pub fn with_weights(gpu: Arc<GpuCompute>, weights: WeightStorage) -> Result<Self> {
        gpu.check()?;
        if weights == WeightStorage::F16 && !gpu.shader_f16 {
            return Err(GpuError::Device(format!(
                "{}: no shader-f16 for f16 weights",
                gpu.adapter()
            )));
        }
        if gpu.max_storage_buffers < ATTENTION_BUFFERS {
            return Err(GpuError::Device(format!(
                "{}: {} storage buffers per shader stage, the attention kernel binds {ATTENTION_BUFFERS}",
                gpu.adapter(),
                gpu.max_storage_buffers
            )));
        }
        let device = &gpu.device;
        let pipeline = |label: &str, source: &str| crate::device::compute_pipeline(device, label, source);
        let tile = include_str!("shaders/nn/tile.wgsl");
        let linear = include_str!("shaders/nn/linear.wgsl");
        let linear_f16 = gpu.shader_f16.then(|| {
            let source = format!(
                "enable f16;\n{tile}{}",
                linear.replace("alias Weight = f32;", "alias Weight = f16;")
            );
            pipeline("nn linear f16", &source)
        });
        let nn = Self {
            weights,
            linear_f16,
            linear: pipeline("nn linear", &format!("{tile}{linear}")),
            layer_norm: pipeline("nn layer_norm", include_str!("shaders/nn/layer_norm.wgsl")),
            gelu: pipeline("nn gelu", include_str!("shaders/nn/gelu.wgsl")),
            attention: pipeline("nn attention", include_str!("shaders/nn/attention.wgsl")),
            conv: pipeline(
                "nn conv",
                &format!("{tile}{}", include_str!("shaders/nn/conv.wgsl")),
            ),
            maps: pipeline("nn maps", include_str!("shaders/nn/maps.wgsl")),
            empty: gpu.storage("empty", &[0u8; 16])?,
            gpu,
        };
        nn.gpu.check()?;
        Ok(nn)
    }

    /// Largest tensor (floats) one binding takes on this adapter.
    pub fn max_binding_floats(&self) -> usize {
        (self.gpu.max_binding / 4) as usize
    }

    /// Copies `values` to the device.
    pub fn upload(&self, values: &[f32]) -> Result<GpuTensor> {
        let buffer = self
            .gpu
            .buffer("tensor", bytemuck::cast_slice(values), TENSOR_USAGE)?;
        Ok(GpuTensor {
            buffer,
            len: values.len(),
            f16: false,
        })
    }

    /// Copies a layer's weights to the device as this [`GpuNn`] stores them ([`WeightStorage`]).
    pub fn upload_weights(&self, values: &[f32]) -> Result<GpuTensor> {
        if self.weights == WeightStorage::F32 {
            return self.upload(values);
        }
        // Rounded to nearest; an odd count padded to whole 32-bit words.
        let mut halves: Vec<u16> = values.iter().map(|&v| half::f16::from_f32(v).to_bits()).collect();
        if halves.len() % 2 == 1 {
            halves.push(0);
        }
        let buffer = self.gpu.buffer(
            "weights f16",
            bytemuck::cast_slice(&halves),
            wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
        )?;
        Ok(GpuTensor {
            buffer,
            len: values.len(),
            f16: true,
        })
    }

    /// How weights are stored.
    pub fn weight_storage(&self) -> WeightStorage {
        self.weights
    }

    /// `len` zeros on the device.
    pub fn zeros(&self, len: usize) -> Result<GpuTensor> {
        Ok(GpuTensor {
            buffer: self.gpu.zeroed("tensor", 4 * len as u64, TENSOR_USAGE)?,
            len,
            f16: false,
        })
    }

    /// Copies a tensor back.
    pub fn read(&self, tensor: &GpuTensor) -> Result<Vec<f32>> {
        if tensor.f16 {
            return Err(GpuError::Input("f16 weights are not read back".into()));
        }
        self.gpu.check()?;
        let size = (4 * tensor.len).max(4) as u64;
        let readback = self.gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut encoder = self.gpu.device.create_command_encoder(&Default::default());
        encoder.copy_buffer_to_buffer(&tensor.buffer, 0, &readback, 0, size);
        let bytes = self.gpu.submit_and_read(encoder, &readback)?;
        Ok(bytemuck::cast_slice::<u8, f32>(&bytes)[..tensor.len].to_vec())
    }

    /// `dst ← src` (same length).
    pub fn copy(&self, src: &GpuTensor, dst: &GpuTensor) -> Result<()> {
        check_len("copy destination", dst, src.len)?;
        self.gpu.check()?;
        let mut encoder = self.gpu.device.create_command_encoder(&Default::default());
        encoder.copy_buffer_to_buffer(&src.buffer, 0, &dst.buffer, 0, (4 * src.len) as u64);
        self.gpu.queue.submit([encoder.finish()]);
        self.gpu.check()
    }

    /// `out[rows, n] ← x[rows, k] · w[n, k]ᵀ + bias` (PyTorch's `Linear`), or `out += …` with
    /// `accumulate` (a residual connection).
    #[allow(clippy::too_many_arguments)]
    pub fn linear(
        &self,
        x: &GpuTensor,
        rows: usize,
        w: &GpuTensor,
        bias: Option<&GpuTensor>,
        (n, k): (usize, usize),
        out: &GpuTensor,
        accumulate: bool,
    ) -> Result<()> {
        self.linear_columns(x, rows, w, bias, (n, k), (out, n, 0), accumulate)
    }

    /// [`Self::linear`] into columns `col0..col0 + n` of `out`'s rows of `stride` floats.
    #[allow(clippy::too_many_arguments)]
    pub fn linear_columns(
        &self,
        x: &GpuTensor,
        rows: usize,
        w: &GpuTensor,
        bias: Option<&GpuTensor>,
        (n, k): (usize, usize),
        (out, stride, col0): (&GpuTensor, usize, usize),
        accumulate: bool,
    ) -> Result<()> {
        check_len("linear input", x, rows * k)?;
        check_weight_len("linear weight", w, n * k)?;
        check_len("linear output", out, rows * stride)?;
        if col0 + n > stride {
            return Err(GpuError::Input(format!(
                "linear output columns {col0}..{} of rows of {stride}",
                col0 + n
            )));
        }
        if let Some(b) = bias {
            check_len("linear bias", b, n)?;
        }
        let flags = u32::from(bias.is_some()) | (u32::from(accumulate) << 1);
        let params = [
            u32_of(rows)?,
            u32_of(n)?,
            u32_of(k)?,
            flags,
            u32_of(stride)?,
            u32_of(col0)?,
            0,
            0,
        ];
        let groups = (u32_of(n.div_ceil(64))?, u32_of(rows.div_ceil(64))?);
        if groups.0 > MAX_GROUPS_X || groups.1 > MAX_GROUPS_X {
            return Err(GpuError::Input(format!(
                "a {rows} × {n} product is too large for one dispatch"
            )));
        }
        let bias = bias.map_or(&self.empty, |b| &b.buffer);
        let pipeline = match (w.f16, &self.linear_f16) {
            (false, _) => &self.linear,
            (true, Some(p)) => p,
            (true, None) => {
                return Err(GpuError::Input(
                    "f16 weights on a device without shader-f16".into(),
                ));
            }
        };
        self.dispatch(
            pipeline,
            bytemuck::cast_slice(&params),
            &[&x.buffer, &w.buffer, bias, &out.buffer],
            (groups.0.max(1), groups.1.max(1)),
        )
    }

    /// Layer norm of each `w.len()`-wide row of `x` into `out` (as PyTorch: biased variance).
    pub fn layer_norm(
        &self,
        x: &GpuTensor,
        w: &GpuTensor,
        b: &GpuTensor,
        eps: f32,
        out: &GpuTensor,
    ) -> Result<()> {
        let cols = w.len;
        if cols == 0 || b.len != cols || !x.len.is_multiple_of(cols) || out.len != x.len {
            return Err(GpuError::Input(format!(
                "layer norm of {} floats with {} weights, {} biases into {} floats",
                x.len, cols, b.len, out.len
            )));
        }
        let rows = x.len / cols;
        let (gx, gy) = split(rows)?;
        let params: [u32; 4] = [u32_of(rows)?, u32_of(cols)?, eps.to_bits(), gx];
        self.dispatch(
            &self.layer_norm,
            bytemuck::cast_slice(&params),
            &[&x.buffer, &w.buffer, &b.buffer, &out.buffer],
            (gx, gy),
        )
    }

    /// GELU (erf form) in place.
    pub fn gelu(&self, x: &GpuTensor) -> Result<()> {
        check_len("GELU input", x, x.len)?;
        let (gx, gy) = split(x.len.div_ceil(256))?;
        let params: [u32; 4] = [u32_of(x.len)?, gx * 256, 0, 0];
        self.dispatch(&self.gelu, bytemuck::cast_slice(&params), &[&x.buffer], (gx, gy))
    }

    /// Multi-head attention `softmax(q'·k'ᵀ)·v` for `batch` items of `heads` heads of `head_dim`,
    /// where q' is q rotated by RoPE2D with `q_rope` and times `scale`, k' is k rotated with
    /// `k_rope`; `out` is `[batch · q.tokens, heads · head_dim]`, row-major.
    #[allow(clippy::too_many_arguments)]
    pub fn attention(
        &self,
        (q, q_rope): (Heads<'_>, Rope<'_>),
        (k, k_rope): (Heads<'_>, Rope<'_>),
        v: Heads<'_>,
        (batch, heads, head_dim): (usize, usize, usize),
        scale: f32,
        out: &GpuTensor,
    ) -> Result<()> {
        let d = head_dim;
        if d == 0 || d > MAX_HEAD_DIM || !d.is_multiple_of(4) {
            return Err(GpuError::Input(format!(
                "head dimension {d}: a multiple of 4 up to {MAX_HEAD_DIM}"
            )));
        }
        if v.tokens != k.tokens {
            return Err(GpuError::Input(format!(
                "attention keys have {} tokens, values {}",
                k.tokens, v.tokens
            )));
        }
        for (what, x) in [("queries", q), ("keys", k), ("values", v)] {
            if x.offset + heads * d > x.stride || x.tensor.len < batch * x.tokens * x.stride {
                return Err(GpuError::Input(format!(
                    "attention {what}: {heads} heads of {d} at {} in rows of {} over {} × {} tokens, {} floats",
                    x.offset, x.stride, batch, x.tokens, x.tensor.len
                )));
            }
        }
        for (what, rope, tokens) in [("query", q_rope, q.tokens), ("key", k_rope, k.tokens)] {
            check_len(&format!("{what} RoPE cos"), rope.cos, tokens * d)?;
            check_len(&format!("{what} RoPE sin"), rope.sin, tokens * d)?;
        }
        check_len("attention output", out, batch * q.tokens * heads * d)?;
        let params: [u32; 12] = [
            u32_of(q.tokens)?,
            u32_of(k.tokens)?,
            u32_of(heads)?,
            u32_of(d)?,
            u32_of(q.stride)?,
            u32_of(q.offset)?,
            u32_of(k.stride)?,
            u32_of(k.offset)?,
            u32_of(v.stride)?,
            u32_of(v.offset)?,
            scale.to_bits(),
            0,
        ];
        let groups = (u32_of(q.tokens.div_ceil(64))?, u32_of(batch * heads)?);
        if groups.0 > MAX_GROUPS_X || groups.1 > MAX_GROUPS_X {
            return Err(GpuError::Input("attention too large for one dispatch".into()));
        }
        self.dispatch(
            &self.attention,
            bytemuck::cast_slice(&params),
            &[
                &q.tensor.buffer,
                &k.tensor.buffer,
                &v.tensor.buffer,
                &q_rope.cos.buffer,
                &q_rope.sin.buffer,
                &k_rope.cos.buffer,
                &k_rope.sin.buffer,
                &out.buffer,
            ],
            (groups.0.max(1), groups.1.max(1)),
        )
    }

    /// A square convolution (zero padding `pad`, stride `stride`) of the channels-last map `x` into
    /// `out`: `weight` is `[c_out, k·k·c_in]` with the reduction in (ky, kx, c_in) order; ReLU on
    /// the input as read with `relu_input`, `residual` (the output's shape) added. Returns the
    /// output's `(h, w)`.
    #[allow(clippy::too_many_arguments)]
    pub fn conv2d(
        &self,
        (x, h, w, c_in): (&GpuTensor, usize, usize, usize),
        weight: &GpuTensor,
        bias: Option<&GpuTensor>,
        (c_out, k, stride, pad): (usize, usize, usize, usize),
        relu_input: bool,
        residual: Option<&GpuTensor>,
        out: &GpuTensor,
    ) -> Result<(usize, usize)> {
        if k == 0 || stride == 0 || h + 2 * pad < k || w + 2 * pad < k {
            return Err(GpuError::Input(format!(
                "a {k}×{k} convolution of stride {stride}, padding {pad} over a {h}×{w} map"
            )));
        }
        let (ho, wo) = ((h + 2 * pad - k) / stride + 1, (w + 2 * pad - k) / stride + 1);
        check_len("convolution input", x, h * w * c_in)?;
        check_len("convolution weight", weight, c_out * k * k * c_in)?;
        check_len("convolution output", out, ho * wo * c_out)?;
        if let Some(b) = bias {
            check_len("convolution bias", b, c_out)?;
        }
        if let Some(r) = residual {
            check_len("convolution residual", r, ho * wo * c_out)?;
        }
        let flags =
            u32::from(bias.is_some()) | (u32::from(relu_input) << 1) | (u32::from(residual.is_some()) << 2);
        let params: [u32; 12] = [
            u32_of(h)?,
            u32_of(w)?,
            u32_of(c_in)?,
            u32_of(ho)?,
            u32_of(wo)?,
            u32_of(c_out)?,
            u32_of(k)?,
            u32_of(stride)?,
            u32_of(pad)?,
            flags,
            0,
            0,
        ];
        let groups = (u32_of(c_out.div_ceil(64))?, u32_of((ho * wo).div_ceil(64))?);
        if groups.0 > MAX_GROUPS_X || groups.1 > MAX_GROUPS_X {
            return Err(GpuError::Input(format!(
                "a {ho}×{wo}×{c_out} convolution is too large for one dispatch"
            )));
        }
        self.dispatch(
            &self.conv,
            bytemuck::cast_slice(&params),
            &[
                &x.buffer,
                &weight.buffer,
                bias.map_or(&self.empty, |b| &b.buffer),
                residual.map_or(&self.empty, |r| &r.buffer),
                &out.buffer,
            ],
            (groups.0.max(1), groups.1.max(1)),
        )?;
        Ok((ho, wo))
    }

    /// `out` ← the ×2 bilinear upsampling (aligned corners) of the `[h, w, c]` map `x`.
    pub fn upsample2(&self, (x, h, w, c): (&GpuTensor, usize, usize, usize), out: &GpuTensor) -> Result<()> {
        if h == 0 || w == 0 {
            return Err(GpuError::Input("cannot upsample an empty map".into()));
        }
        self.map_op(MapOp::Upsample2, (x, h, w, c), (2 * h, 2 * w), 1, out)
    }

    /// `out` ← the top-left `ho × wo` of the `[h, w, c]` map `x`.
    pub fn crop(
        &self,
        (x, h, w, c): (&GpuTensor, usize, usize, usize),
        (ho, wo): (usize, usize),
        out: &GpuTensor,
    ) -> Result<()> {
        if ho > h || wo > w {
            return Err(GpuError::Input(format!("cannot crop a {h}×{w} map to {ho}×{wo}")));
        }
        self.map_op(MapOp::Crop, (x, h, w, c), (ho, wo), 1, out)
    }

    /// `out` ← `[f·h, f·w, c]` from the `[h, w, f·f·c]` map `x` (channel `(i·f + j)·c + ch` of
    /// pixel `(y, x)` to channel `ch` of pixel `(f·y + i, f·x + j)`).
    pub fn depth_to_space(
        &self,
        (x, h, w, c): (&GpuTensor, usize, usize, usize),
        f: usize,
        out: &GpuTensor,
    ) -> Result<()> {
        check_len("depth-to-space input", x, h * w * f * f * c)?;
        self.map_op(MapOp::DepthToSpace, (x, h, w, c), (f * h, f * w), f, out)
    }

    /// `y += x` (same length).
    pub fn add(&self, x: &GpuTensor, y: &GpuTensor) -> Result<()> {
        check_len("sum", y, x.len)?;
        self.map_op(MapOp::Add, (x, 1, 1, x.len), (1, 1), 1, y)
    }

    fn map_op(
        &self,
        op: MapOp,
        (x, h, w, c): (&GpuTensor, usize, usize, usize),
        (ho, wo): (usize, usize),
        factor: usize,
        out: &GpuTensor,
    ) -> Result<()> {
        if op != MapOp::DepthToSpace {
            check_len("map input", x, h * w * c)?;
        }
        check_len("map output", out, ho * wo * c)?;
        let (gx, gy) = split((ho * wo * c).div_ceil(256))?;
        let params: [u32; 8] = [
            op as u32,
            u32_of(h)?,
            u32_of(w)?,
            u32_of(c)?,
            u32_of(ho)?,
            u32_of(wo)?,
            u32_of(factor)?,
            gx * 256,
        ];
        self.dispatch(
            &self.maps,
            bytemuck::cast_slice(&params),
            &[&x.buffer, &out.buffer],
            (gx, gy),
        )
    }

    /// Records and submits one dispatch of `pipeline` with the uniform `params` at binding 0 and
    /// `buffers` at bindings 1, 2, …
    fn dispatch(
        &self,
        pipeline: &wgpu::ComputePipeline,
        params: &[u8],
        buffers: &[&wgpu::Buffer],
        (gx, gy): (u32, u32),
    ) -> Result<()> {
        self.gpu.check()?;
        let device = &self.gpu.device;
        let uniform = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("params"),
            contents: params,
            usage: wgpu::BufferUsages::UNIFORM,
        });
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: uniform.as_entire_binding(),
        }];
        entries.extend(
            buffers
                .iter()
                .zip(1u32..)
                .map(|(b, binding)| wgpu::BindGroupEntry {
                    binding,
                    resource: b.as_entire_binding(),
                }),
        );
        let bind = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout: &pipeline.get_bind_group_layout(0),
            entries: &entries,
        });
        let mut encoder = device.create_command_encoder(&Default::default());
        {
            let mut pass = encoder.begin_compute_pass(&Default::default());
            pass.set_pipeline(pipeline);
            pass.set_bind_group(0, &bind, &[]);
            pass.dispatch_workgroups(gx, gy, 1);
        }
        self.gpu.queue.submit([encoder.finish()]);
        self.gpu.check()
    }
}

/// The modes of `shaders/nn/maps.wgsl`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum MapOp {
    Upsample2 = 0,
    Crop = 1,
    DepthToSpace = 2,
    Add = 3,
}

/// `t` holds `want` f32 values (f16 weights go only where [`check_weight_len`] checks).
fn check_len(what: &str, t: &GpuTensor, want: usize) -> Result<()> {
    if t.f16 {
        return Err(GpuError::Input(format!("{what}: f16 values where f32 are read")));
    }
    check_weight_len(what, t, want)
}

/// `t` holds `want` values, f32 or f16.
fn check_weight_len(what: &str, t: &GpuTensor, want: usize) -> Result<()> {
    if t.len == want {
        Ok(())
    } else {
        Err(GpuError::Input(format!(
            "{what}: {} floats, expected {want}",
            t.len
        )))
    }
}

fn u32_of(v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| GpuError::Input(format!("{v} is too large for the GPU kernels")))
}

/// `n` workgroups as (per dispatch row, rows).
fn split(n: usize) -> Result<(u32, u32)> {
    let n = u32_of(n.max(1))?;
    let x = n.min(MAX_GROUPS_X);
    Ok((x, n.div_ceil(x)))
}
