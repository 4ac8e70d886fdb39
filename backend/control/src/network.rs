//! The PixelReact / ObjectReact waypoint network (the published controller, costmap branch only):
//! a small ResNet encoder (7×7 stem, max-pool, two stages of basic blocks, global mean pool), a
//! 1024-wide embedding, an MLP 1024 → 256 → 32 and two heads: a distance (1) and a rollout of
//! [`WAYPOINTS`] × (x, y, cos, sin). x and y are predicted as deltas and summed along the rollout
//! (units of [`WAYPOINT_SPACING`] metres, x forward, y left); (cos, sin) of the relative yaw are
//! L2-normalised.

use candle_core::{D, Module, ModuleT, Result, Tensor};
use candle_nn::{BatchNorm, Linear, VarBuilder};
use serde::{Deserialize, Serialize};

#[cfg(doc)]
use crate::encoding::EncodedCostmap;
use crate::encoding::{CHANNELS, INPUT_HW};
use crate::ops;

/// Waypoints of one rollout.
pub const WAYPOINTS: usize = 10;
/// Metres per unit of the predicted x and y (the published `metric_waypoint_spacing`).
pub const WAYPOINT_SPACING: f32 = 0.2;

/// Sizes of the network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PixelReactConfig {
    /// Input channels (the encoding's 8).
    pub in_channels: usize,
    /// Input size (height, width).
    pub input_hw: (usize, usize),
    /// Channels of the 7×7 stem.
    pub stem: usize,
    /// Channels of the two stages (the second halves the resolution).
    pub stages: [usize; 2],
    /// Basic blocks per stage.
    pub blocks: usize,
    /// Width of the embedding after the pooled features.
    pub embed: usize,
    /// Hidden widths of the MLP.
    pub hidden: [usize; 2],
}

impl PixelReactConfig {
    /// The published controller (about 1.48 M parameters, 162 M multiply-adds per costmap).
    pub fn published() -> Self {
        Self {
            in_channels: CHANNELS,
            input_hw: INPUT_HW,
            stem: 64,
            stages: [64, 128],
            blocks: 3,
            embed: 1024,
            hidden: [256, 32],
        }
    }

    /// A smaller variant for CPU training: a quarter of the channels' multiply-adds.
    pub fn small() -> Self {
        Self {
            stem: 32,
            stages: [32, 64],
            blocks: 2,
            embed: 256,
            ..Self::published()
        }
    }

    /// Multiply-adds of one forward pass on one costmap (convolutions and linear layers).
    pub fn macs(&self) -> usize {
        let (h, w) = self.input_hw;
        let down = |n: usize| n.div_ceil(2);
        let (h1, w1) = (down(h), down(w)); // stem, stride 2
        let (h2, w2) = (down(h1), down(w1)); // max-pool
        let (h3, w3) = (down(h2), down(w2)); // stage 2
        let [c1, c2] = self.stages;
        let mut macs = h1 * w1 * self.stem * self.in_channels * 49;
        macs += h2 * w2 * 9 * (self.stem * c1 + c1 * c1 * (2 * self.blocks - 1));
        if self.stem != c1 {
            macs += h2 * w2 * self.stem * c1;
        }
        macs += h3 * w3 * (9 * (c1 * c2 + c2 * c2 * (2 * self.blocks - 1)) + c1 * c2);
        macs + c2 * self.embed
            + self.embed * self.hidden[0]
            + self.hidden[0] * self.hidden[1]
            + self.hidden[1] * (1 + 4 * WAYPOINTS)
    }
}

/// The network's outputs for a batch.
#[derive(Debug, Clone)]
pub struct Rollout {
    /// `[B]` predicted distance to the goal.
    pub distance: Tensor,
    /// `[B, WAYPOINTS, 4]`: cumulative x, y (waypoint-spacing units), then unit (cos, sin).
    pub waypoints: Tensor,
}

/// Convolution (no bias) + batch norm on channels-last maps. The convolution is an explicit patch
/// matrix and one matrix product, so its gradient is two matrix products as well: candle's own
/// CPU convolution gradients (a direct transposed convolution) made training several times slower.
#[derive(Debug, Clone)]
struct ConvBn {
    /// `[C_out, k·k·C_in]`, columns ordered (ky, kx, c_in).
    weight: Tensor,
    k: usize,
    stride: usize,
    bn: BatchNorm,
}

impl ConvBn {
    fn new(c_in: usize, c_out: usize, k: usize, stride: usize, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(
            (c_out, k * k * c_in),
            "conv.weight",
            candle_nn::init::DEFAULT_KAIMING_NORMAL,
        )?;
        Ok(Self {
            weight,
            k,
            stride,
            bn: candle_nn::batch_norm(c_out, 1e-5, vb.pp("bn"))?,
        })
    }

    /// `[B, H, W, C_in]` → `[B, H_out, W_out, C_out]` ("same" padding, stride 1 or 2).
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let patches = if self.k == 1 && self.stride == 1 {
            x.clone()
        } else {
            ops::patches(x, self.k, self.stride, self.k / 2)?
        };
        let (b, ho, wo, kc) = patches.dims4()?;
        if kc != self.weight.dim(1)? {
            candle_core::bail!(
                "convolution expects {} patch values, got {kc}",
                self.weight.dim(1)?
            );
        }
        let y = patches.reshape((b * ho * wo, kc))?.matmul(&self.weight.t()?)?;
        let y = self.bn.forward_t(&y, train)?;
        y.reshape((b, ho, wo, self.weight.dim(0)?))
    }
}

#[derive(Debug, Clone)]
struct BasicBlock {
    a: ConvBn,
    b: ConvBn,
    shortcut: Option<ConvBn>,
}

impl BasicBlock {
    fn new(c_in: usize, c_out: usize, stride: usize, vb: VarBuilder) -> Result<Self> {
        let shortcut = if stride != 1 || c_in != c_out {
            Some(ConvBn::new(c_in, c_out, 1, stride, vb.pp("shortcut"))?)
        } else {
            None
        };
        Ok(Self {
            a: ConvBn::new(c_in, c_out, 3, stride, vb.pp("a"))?,
            b: ConvBn::new(c_out, c_out, 3, 1, vb.pp("b"))?,
            shortcut,
        })
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let y = self.a.forward_t(x, train)?.relu()?;
        let y = self.b.forward_t(&y, train)?;
        let skip = match &self.shortcut {
            Some(s) => s.forward_t(x, train)?,
            None => x.clone(),
        };
        (y + skip)?.relu()
    }
}

/// The waypoint network.
#[derive(Debug, Clone)]
pub struct PixelReactNet {
    config: PixelReactConfig,
    stem: ConvBn,
    blocks: Vec<BasicBlock>,
    embed: Linear,
    mlp: [Linear; 2],
    distance: Linear,
    action: Linear,
}

impl PixelReactNet {
    /// Builds the network with its variables under `vb` (a `VarMap` for training, or loaded weights).
    pub fn new(config: &PixelReactConfig, vb: VarBuilder) -> Result<Self> {
        let [c1, c2] = config.stages;
        let mut blocks = Vec::with_capacity(2 * config.blocks);
        for i in 0..config.blocks {
            let c_in = if i == 0 { config.stem } else { c1 };
            blocks.push(BasicBlock::new(c_in, c1, 1, vb.pp(format!("stage1.{i}")))?);
        }
        for i in 0..config.blocks {
            let (c_in, stride) = if i == 0 { (c1, 2) } else { (c2, 1) };
            blocks.push(BasicBlock::new(c_in, c2, stride, vb.pp(format!("stage2.{i}")))?);
        }
        Ok(Self {
            config: config.clone(),
            stem: ConvBn::new(config.in_channels, config.stem, 7, 2, vb.pp("stem"))?,
            blocks,
            embed: candle_nn::linear(c2, config.embed, vb.pp("embed"))?,
            mlp: [
                candle_nn::linear(config.embed, config.hidden[0], vb.pp("mlp.0"))?,
                candle_nn::linear(config.hidden[0], config.hidden[1], vb.pp("mlp.1"))?,
            ],
            distance: candle_nn::linear(config.hidden[1], 1, vb.pp("distance"))?,
            action: candle_nn::linear(config.hidden[1], 4 * WAYPOINTS, vb.pp("action"))?,
        })
    }

    /// The sizes.
    pub fn config(&self) -> &PixelReactConfig {
        &self.config
    }

    /// `x` is `[B, H, W, in_channels]` (channels last, as [`EncodedCostmap`] stores it); `train` selects batch statistics (and updates the running
    /// ones) in the batch norms.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Rollout> {
        self.heads(&self.embed_t(x, train)?)
    }

    /// The costmap embedding `[B, embed]` (after its ReLU): what the published `goal_uses_context`
    /// averages over the current and previous costmaps before [`Self::heads`].
    pub fn embed_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let y = self.stem.forward_t(x, train)?.relu()?;
        // Max-pool 3×3, stride 2, padding 1.
        let mut y = ops::max_pool(&y, 3, 2, 1)?;
        for block in &self.blocks {
            y = block.forward_t(&y, train)?;
        }
        let pooled = y.mean(2)?.mean(1)?; // [B, C]
        self.embed.forward(&pooled)?.relu()
    }

    /// The MLP and the two heads on embeddings `[B, embed]`.
    pub fn heads(&self, e: &Tensor) -> Result<Rollout> {
        let h = self.mlp[0].forward(e)?.relu()?;
        let h = self.mlp[1].forward(&h)?.relu()?;
        let distance = self.distance.forward(&h)?.squeeze(D::Minus1)?;
        let b = h.dim(0)?;
        let raw = self.action.forward(&h)?.reshape((b, WAYPOINTS, 4))?;
        let xy = raw.narrow(2, 0, 2)?.cumsum(1)?;
        let angle = raw.narrow(2, 2, 2)?;
        let norm = angle.sqr()?.sum_keepdim(2)?.sqrt()?.clamp(1e-6, f32::INFINITY)?;
        let angle = angle.broadcast_div(&norm)?;
        Ok(Rollout {
            distance,
            waypoints: Tensor::cat(&[&xy, &angle], 2)?,
        })
    }
}

/// The published `goal_uses_context` at inference: the embeddings of the last `previous` costmaps
/// are kept and averaged with the current one before the heads, so that one badly matched view
/// moves the rollout by a sixth (with 5 previous) instead of all the way.
#[derive(Debug, Clone)]
pub struct EmbeddingContext {
    previous: usize,
    embeddings: std::collections::VecDeque<Tensor>,
}

impl EmbeddingContext {
    /// Averages over the current and up to `previous` earlier embeddings (0: the current only).
    pub fn new(previous: usize) -> Self {
        Self {
            previous,
            embeddings: std::collections::VecDeque::with_capacity(previous + 1),
        }
    }

    /// Earlier embeddings averaged with the current one.
    pub fn previous(&self) -> usize {
        self.previous
    }

    /// Adds the current embedding `[B, embed]` and returns the mean over it and the kept history.
    pub fn push_and_mean(&mut self, current: Tensor) -> Result<Tensor> {
        if self.previous == 0 {
            return Ok(current);
        }
        if self.embeddings.len() > self.previous {
            self.embeddings.pop_front();
        }
        self.embeddings.push_back(current);
        let stacked = Tensor::stack(&self.embeddings.iter().collect::<Vec<_>>(), 0)?;
        stacked.mean(0)
    }
}

/// For a sequence of embeddings `[T, embed]` (one per step of a drive, in order), the mean that
/// [`EmbeddingContext`] gives at each step: row `t` averages rows `t - previous ..= t` (fewer at the
/// start). Training the heads on these is training them for what the controller feeds them.
pub fn context_means(embeddings: &Tensor, previous: usize) -> Result<Tensor> {
    let (steps, width) = embeddings.dims2()?;
    let rows = embeddings.to_vec2::<f32>()?;
    let mut means = Vec::with_capacity(steps * width);
    let mut sum = vec![0f64; width];
    for t in 0..steps {
        for (s, v) in sum.iter_mut().zip(&rows[t]) {
            *s += f64::from(*v);
        }
        if t > previous {
            for (s, v) in sum.iter_mut().zip(&rows[t - previous - 1]) {
                *s -= f64::from(*v);
            }
        }
        let n = (t.min(previous) + 1) as f64;
        means.extend(sum.iter().map(|s| (s / n) as f32));
    }
    Tensor::from_vec(means, (steps, width), embeddings.device())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn published_size_matches_the_reference_notes() {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let cfg = PixelReactConfig::published();
        let _net = PixelReactNet::new(&cfg, vb).unwrap();
        let params: usize = varmap.all_vars().iter().map(|v| v.elem_count()).sum();
        // The notes: about 1.48 M parameters and 162 M multiply-adds.
        assert!((1_400_000..1_560_000).contains(&params), "{params} parameters");
        let macs = cfg.macs();
        assert!((150_000_000..175_000_000).contains(&macs), "{macs} MACs");
    }

    #[test]
    fn convolution_matches_candle_nchw() {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        for (k, stride, (h, w)) in [(3, 1, (5, 6)), (3, 2, (15, 20)), (7, 2, (12, 16)), (1, 2, (7, 8))] {
            let layer = ConvBn::new(3, 4, k, stride, vb.pp(format!("c{k}{stride}{h}"))).unwrap();
            let x = Tensor::randn(0f32, 1.0, (2, h, w, 3), &Device::Cpu).unwrap();
            // Reference: candle's NCHW convolution with the weight rearranged to [C_out, C_in, k, k].
            let kernel = layer
                .weight
                .reshape((4, k, k, 3))
                .unwrap()
                .permute((0, 3, 1, 2))
                .unwrap();
            let want = x
                .permute((0, 3, 1, 2))
                .unwrap()
                .contiguous()
                .unwrap()
                .conv2d(&kernel.contiguous().unwrap(), k / 2, stride, 1, 1)
                .unwrap()
                .permute((0, 2, 3, 1))
                .unwrap();
            let bare = ConvBn {
                bn: candle_nn::BatchNorm::new_no_bias(
                    4,
                    Tensor::zeros(4, DType::F32, &Device::Cpu).unwrap(),
                    Tensor::ones(4, DType::F32, &Device::Cpu).unwrap(),
                    0.0,
                )
                .unwrap(),
                ..layer.clone()
            };
            let got = bare.forward_t(&x, false).unwrap();
            assert_eq!(got.dims(), want.dims(), "k={k} s={stride}");
            let diff = (got - want)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(diff < 1e-4, "k={k} s={stride}: {diff}");
            // Trainable.
            let loss = layer
                .forward_t(&x, true)
                .unwrap()
                .sqr()
                .unwrap()
                .mean_all()
                .unwrap();
            assert!(loss.backward().unwrap().get(&layer.weight).is_some());
        }
    }

    #[test]
    fn max_pool_matches_a_direct_loop() {
        for (h, w) in [(30, 40), (7, 5), (1, 2)] {
            let x = Tensor::rand(0f32, 1.0, (2, h, w, 3), &Device::Cpu).unwrap();
            let got = ops::max_pool(&x, 3, 2, 1).unwrap();
            let (oh, ow) = (h.div_ceil(2), w.div_ceil(2));
            assert_eq!(got.dims(), &[2, oh, ow, 3]);
            let xs: Vec<Vec<Vec<Vec<f32>>>> = (0..2).map(|i| x.get(i).unwrap().to_vec3().unwrap()).collect();
            let gs: Vec<Vec<Vec<Vec<f32>>>> =
                (0..2).map(|i| got.get(i).unwrap().to_vec3().unwrap()).collect();
            for bi in 0..2 {
                for oy in 0..oh {
                    for ox in 0..ow {
                        for ci in 0..3 {
                            let mut m = 0f32;
                            for y in (2 * oy).saturating_sub(1)..(2 * oy + 2).min(h) {
                                for xx in (2 * ox).saturating_sub(1)..(2 * ox + 2).min(w) {
                                    m = m.max(xs[bi][y][xx][ci]);
                                }
                            }
                            assert_eq!(gs[bi][oy][ox][ci], m);
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn outputs_are_cumulative_and_unit_angles() {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let net = PixelReactNet::new(&PixelReactConfig::small(), vb).unwrap();
        let x = Tensor::randn(0f32, 1.0, (3, 60, 80, CHANNELS), &Device::Cpu).unwrap();
        let out = net.forward_t(&x, false).unwrap();
        assert_eq!(out.distance.dims(), &[3]);
        assert_eq!(out.waypoints.dims(), &[3, WAYPOINTS, 4]);
        let w = out.waypoints.to_vec3::<f32>().unwrap();
        for rollout in &w {
            for p in rollout {
                assert!((p[2].hypot(p[3]) - 1.0).abs() < 1e-4);
            }
        }
        // Deterministic in evaluation mode.
        let again = net
            .forward_t(&x, false)
            .unwrap()
            .waypoints
            .to_vec3::<f32>()
            .unwrap();
        assert_eq!(w, again);
    }

    #[test]
    fn context_means_match_the_running_context() {
        let steps = 9;
        let e = Tensor::randn(0f32, 1.0, (steps, 5), &Device::Cpu).unwrap();
        for previous in [0, 1, 5, 12] {
            let means = context_means(&e, previous).unwrap().to_vec2::<f32>().unwrap();
            let mut running = EmbeddingContext::new(previous);
            for (t, mean) in means.iter().enumerate() {
                let got = running
                    .push_and_mean(e.narrow(0, t, 1).unwrap())
                    .unwrap()
                    .squeeze(0)
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap();
                // Brute force: the plain mean of the window.
                let first = t.saturating_sub(previous);
                let window = e.narrow(0, first, t - first + 1).unwrap().mean(0).unwrap();
                let want = window.to_vec1::<f32>().unwrap();
                for k in 0..5 {
                    assert!((mean[k] - want[k]).abs() < 1e-5, "t {t} previous {previous}");
                    assert!((got[k] - want[k]).abs() < 1e-5, "t {t} previous {previous}");
                }
            }
        }
    }
}
