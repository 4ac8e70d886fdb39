//! Controller weights shipped inside the binary, so `sim episode`, `eval` and the server drive with
//! no files to fetch (trained with `mast3r-nav train fit`; data, settings and results:
//! `weights/README.md`).

use crate::method::{Method, NetworkSize};

const PIXELREACT_SMALL: &[u8] = include_bytes!("../../../weights/pixelreact-small.safetensors");
const WAYOBJECT_SMALL: &[u8] = include_bytes!("../../../weights/wayobject-small.safetensors");

/// The shipped weights of a learnt method for a network size.
pub fn shipped(method: Method, network: NetworkSize) -> Option<&'static [u8]> {
    match (method, network) {
        (Method::PixelReact, NetworkSize::Small) => Some(PIXELREACT_SMALL),
        (Method::WayObject, NetworkSize::Small) => Some(WAYOBJECT_SMALL),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_weights_load_into_their_networks() {
        for method in [Method::PixelReact, Method::WayObject] {
            let bytes = shipped(method, NetworkSize::Small).unwrap();
            let net = mnav_control::load_network(
                &mnav_control::PixelReactConfig::small(),
                bytes,
                &candle_core::Device::Cpu,
            );
            assert!(net.is_ok(), "{method}: {:?}", net.err());
            // They drive with the published goal_uses_context: 5 earlier views averaged.
            assert_eq!(mnav_control::weights_context(bytes).unwrap(), 5, "{method}");
        }
        assert!(shipped(Method::PixelReact, NetworkSize::Published).is_none());
        assert!(
            Method::PixelReact
                .weights(NetworkSize::Published, None)
                .unwrap_err()
                .to_string()
                .contains("--weights")
        );
        assert!(matches!(
            Method::Analytic.weights(NetworkSize::Small, None),
            Err(crate::NavError::NotLearnt { .. })
        ));
    }
}
