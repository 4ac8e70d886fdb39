//! Controller weights shipped inside the binary, so `sim episode`, `eval` and the server drive with
//! no files to fetch (trained with `mast3r-nav train fit`; data, settings and results:
//! `weights/README.md`).

use crate::method::{Method, NetworkSize};

const PIXELREACT_SMALL: &[u8] = include_bytes!("../../../weights/pixelreact-small.safetensors");
const PIXELREACT_SMALL_RGBD: &[u8] = include_bytes!("../../../weights/pixelreact-small-rgbd.safetensors");
const WAYOBJECT_SMALL: &[u8] = include_bytes!("../../../weights/wayobject-small.safetensors");

/// Whose costmaps a controller drives on, which picks the shipped weights tuned for them: the
/// oracle's (and MASt3R's, the dense matcher it stands in for) or the RGB-D matcher's, whose
/// coverage differs (PixelReact only; WayObject has one file for both).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum CostmapSource {
    #[default]
    Oracle,
    Rgbd,
}

impl From<crate::rgbd::EpisodeMatcher> for CostmapSource {
    fn from(matcher: crate::rgbd::EpisodeMatcher) -> Self {
        match matcher {
            crate::rgbd::EpisodeMatcher::Oracle => CostmapSource::Oracle,
            crate::rgbd::EpisodeMatcher::Rgbd => CostmapSource::Rgbd,
        }
    }
}

/// The shipped weights of a learnt method for a network size and the costmaps it drives on.
pub fn shipped(method: Method, network: NetworkSize, source: CostmapSource) -> Option<&'static [u8]> {
    match (method, network, source) {
        (Method::PixelReact, NetworkSize::Small, CostmapSource::Oracle) => Some(PIXELREACT_SMALL),
        (Method::PixelReact, NetworkSize::Small, CostmapSource::Rgbd) => Some(PIXELREACT_SMALL_RGBD),
        (Method::WayObject, NetworkSize::Small, _) => Some(WAYOBJECT_SMALL),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_weights_load_into_their_networks() {
        for (method, source) in [
            (Method::PixelReact, CostmapSource::Oracle),
            (Method::PixelReact, CostmapSource::Rgbd),
            (Method::WayObject, CostmapSource::Oracle),
        ] {
            let bytes = shipped(method, NetworkSize::Small, source).unwrap();
            let net = mnav_control::load_network(
                &mnav_control::PixelReactConfig::small(),
                bytes,
                &candle_core::Device::Cpu,
            );
            assert!(net.is_ok(), "{method}: {:?}", net.err());
            // They drive with the published goal_uses_context: 5 earlier views averaged.
            assert_eq!(mnav_control::weights_context(bytes).unwrap(), 5, "{method}");
        }
        assert_ne!(
            shipped(Method::PixelReact, NetworkSize::Small, CostmapSource::Rgbd),
            shipped(Method::PixelReact, NetworkSize::Small, CostmapSource::Oracle)
        );
        assert!(shipped(Method::PixelReact, NetworkSize::Published, CostmapSource::Oracle).is_none());
        assert!(
            Method::PixelReact
                .weights(NetworkSize::Published, None, CostmapSource::Oracle)
                .unwrap_err()
                .to_string()
                .contains("--weights")
        );
        assert!(matches!(
            Method::Analytic.weights(NetworkSize::Small, None, CostmapSource::Oracle),
            Err(crate::NavError::NotLearnt { .. })
        ));
    }
}
