//! Controller weights shipped inside the binary, so `sim episode`, `eval` and the server drive with
//! no files to fetch (trained here with `mast3r-nav train fit`; data, settings and results:
//! `weights/README.md`).

const PIXELREACT_SMALL: &[u8] = include_bytes!("../../../weights/pixelreact-small.safetensors");
const WAYOBJECT_SMALL: &[u8] = include_bytes!("../../../weights/wayobject-small.safetensors");

/// The shipped weights of a learnt controller (`pixelreact` or `wayobject`) for a network size.
pub fn weights(controller: &str, network: &str) -> Option<&'static [u8]> {
    match (controller, network) {
        ("pixelreact", "small") => Some(PIXELREACT_SMALL),
        ("wayobject", "small") => Some(WAYOBJECT_SMALL),
        _ => None,
    }
}

/// Weights from `path`, or the shipped ones when no path is given.
pub fn load(controller: &str, network: &str, path: Option<&std::path::Path>) -> anyhow::Result<Vec<u8>> {
    use anyhow::Context;
    match path {
        Some(p) => std::fs::read(p).with_context(|| {
            format!(
                "reading {} (train weights with `mast3r-nav train fit`)",
                p.display()
            )
        }),
        None => weights(controller, network).map(<[u8]>::to_vec).with_context(|| {
            format!("no shipped {controller} weights for the {network} network: pass --weights")
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_weights_load_into_their_networks() {
        for name in ["pixelreact", "wayobject"] {
            let bytes = weights(name, "small").unwrap();
            let net = mnav_control::load_network(
                &mnav_control::PixelReactConfig::small(),
                bytes,
                &candle_core::Device::Cpu,
            );
            assert!(net.is_ok(), "{name}: {:?}", net.err());
            // They drive with the published goal_uses_context: 5 earlier views averaged.
            assert_eq!(mnav_control::weights_context(bytes).unwrap(), 5, "{name}");
        }
        assert!(weights("pixelreact", "published").is_none());
        assert!(
            load("pixelreact", "published", None)
                .unwrap_err()
                .to_string()
                .contains("--weights")
        );
    }
}
