//! The learnt part of a controller: a view's costmap (and, for WayObject, its object instances)
//! encoded and run through the PixelReact network to a waypoint rollout.

use candle_core::{Device, Tensor};
use mnav_control::dataset::{NO_OBJECT, PLANE};
use mnav_control::encoding::INPUT_HW;
use mnav_control::{
    CostInput, EmbeddingContext, PixelReactConfig, PixelReactNet, Sample, load_network, wayobject_goalness,
    waypixel_goalness, weights_context,
};
use mnav_core::{WayPixelCostmap, Waypoint};
use mnav_sim::navigation::object_costs;
use mnav_sim::render::Frame;

use crate::NavError;

/// A loaded network and its embedding context.
pub struct WaypointPredictor {
    net: PixelReactNet,
    input: CostInput,
    context: EmbeddingContext,
}

impl WaypointPredictor {
    /// Loads the weights (from `train fit` or `train context`) for `config`; the network reads
    /// `input` costmaps and averages as many earlier views as the weights were trained for.
    pub fn load(weights: &[u8], config: &PixelReactConfig, input: CostInput) -> Result<Self, NavError> {
        let net = load_network(config, weights, &Device::Cpu).map_err(NavError::Weights)?;
        let previous = weights_context(weights).map_err(NavError::Weights)?;
        Ok(Self {
            net,
            input,
            context: EmbeddingContext::new(previous),
        })
    }

    /// Averages the embeddings of the current and `previous` earlier costmaps (the published
    /// `goal_uses_context`; 0 reads the current costmap alone), whatever the weights say.
    pub fn with_context(mut self, previous: usize) -> Self {
        self.context = EmbeddingContext::new(previous);
        self
    }

    /// The earlier views averaged with the current one.
    pub fn context(&self) -> usize {
        self.context.previous()
    }

    /// The rollout `[x forward, y left, cos, sin]` (0.2 m units) for a costed `frame`.
    pub fn predict(&mut self, frame: &Frame, costmap: &WayPixelCostmap) -> Result<Vec<Waypoint>, NavError> {
        let sample = match self.input {
            CostInput::WayObject => view_sample(frame, costmap),
            CostInput::WayPixel => waypixel_sample(costmap),
        };
        self.predict_sample(&sample)
    }

    /// [`Self::predict`] for a WayPixel network, which needs no object instances (real cameras).
    pub fn predict_waypixel(&mut self, costmap: &WayPixelCostmap) -> Result<Vec<Waypoint>, NavError> {
        if self.input != CostInput::WayPixel {
            return Err(NavError::NeedsInstances);
        }
        self.predict_sample(&waypixel_sample(costmap))
    }

    /// The rollout for a view's goal-ness planes (a [`Sample`]'s labels are not read).
    pub fn predict_sample(&mut self, sample: &Sample) -> Result<Vec<Waypoint>, NavError> {
        let (oh, ow) = INPUT_HW;
        let x = Tensor::from_vec(sample.encode(self.input).data, (1, oh, ow, 8), &Device::Cpu)?;
        let embedding = self.net.embed_t(&x, false)?;
        let out = self.net.heads(&self.context.push_and_mean(embedding)?)?;
        Ok(out
            .waypoints
            .squeeze(0)?
            .to_vec2::<f32>()?
            .into_iter()
            .map(|w| Waypoint::new(w[0], w[1], w[2], w[3]))
            .collect())
    }
}

/// A costed view as an unlabelled sample: both goal-ness planes (WayPixel, and WayObject from the
/// view's object instances); training sets the labels.
pub fn view_sample(frame: &Frame, costmap: &WayPixelCostmap) -> Sample {
    let (h, w) = (frame.height as usize, frame.width as usize);
    Sample {
        wayobject: wayobject_goalness(&frame.instance, (h, w), &object_costs(frame, costmap), NO_OBJECT),
        ..waypixel_sample(costmap)
    }
}

/// The WayPixel plane alone, unlabelled (a real camera has no object instances).
pub fn waypixel_sample(costmap: &WayPixelCostmap) -> Sample {
    Sample {
        waypixel: waypixel_goalness(costmap),
        wayobject: vec![NO_OBJECT; PLANE],
        waypoints: [Waypoint::default(); mnav_control::WAYPOINTS],
        distance: 0.0,
    }
}

impl std::fmt::Debug for WaypointPredictor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WaypointPredictor")
            .field("input", &self.input)
            .finish_non_exhaustive()
    }
}
