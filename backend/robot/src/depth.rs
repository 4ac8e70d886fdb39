//! Depth images on ROS 2 topics (REP 118): `sensor_msgs/Image` in `16UC1` (or `mono16`)
//! millimetres, 0 invalid, as OpenNI-style drivers publish `depth/image_raw`, or `32FC1` metres,
//! NaN/±inf invalid, as `depth/image` carries it.

use mnav_core::{DepthImage, ImageSize};

use crate::msgs::{Header, Image};

/// The depth a `sensor_msgs/Image` carries, or why it cannot be read.
pub fn depth_from_image(image: &Image) -> Result<DepthImage, String> {
    let bytes_per_pixel = match image.encoding.as_str() {
        "16UC1" | "mono16" => 2,
        "32FC1" => 4,
        other => {
            return Err(format!(
                "unsupported depth encoding {other:?} (16UC1 millimetres or 32FC1 metres)"
            ));
        }
    };
    let big = image.is_bigendian != 0;
    let size = ImageSize::new(image.width, image.height);
    let rows = image.rows(bytes_per_pixel, "depth image")?;
    let made = if bytes_per_pixel == 2 {
        let mm: Vec<u16> = rows
            .flat_map(|line| line.chunks_exact(2))
            .map(|b| {
                let b = [b[0], b[1]];
                if big {
                    u16::from_be_bytes(b)
                } else {
                    u16::from_le_bytes(b)
                }
            })
            .collect();
        DepthImage::from_millimetres(size, &mm)
    } else {
        let metres: Vec<f32> = rows
            .flat_map(|line| line.chunks_exact(4))
            .map(|b| {
                let b = [b[0], b[1], b[2], b[3]];
                if big {
                    f32::from_be_bytes(b)
                } else {
                    f32::from_le_bytes(b)
                }
            })
            .collect();
        DepthImage::from_metres(size, metres)
    };
    made.map_err(|e| e.to_string())
}

/// `depth` as a `16UC1` image in millimetres (little-endian, 0 invalid): the raw depth of
/// OpenNI-style drivers, half the bandwidth of `32FC1`.
pub fn depth_to_image(header: Header, depth: &DepthImage) -> Image {
    let size = depth.size();
    Image {
        header,
        height: size.height,
        width: size.width,
        encoding: "16UC1".to_string(),
        is_bigendian: 0,
        step: size.width * 2,
        data: depth
            .to_millimetres()
            .iter()
            .flat_map(|mm| mm.to_le_bytes())
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mnav_core::Pixel;

    fn image(encoding: &str, width: u32, height: u32, step: u32, big: bool, data: Vec<u8>) -> Image {
        Image {
            header: Header::default(),
            height,
            width,
            encoding: encoding.to_string(),
            is_bigendian: u8::from(big),
            step,
            data,
        }
    }

    #[test]
    fn millimetres_in_either_byte_order_with_padded_rows() {
        // 2×2, rows padded to 6 bytes with junk; 0 is invalid.
        let rows = |big: bool| -> Vec<u8> {
            let word = |v: u16| if big { v.to_be_bytes() } else { v.to_le_bytes() };
            [[1500, 0], [250, 65535]]
                .iter()
                .flat_map(|row| [word(row[0]), word(row[1]), [0xAA, 0xAA]].concat())
                .collect()
        };
        for big in [false, true] {
            let d = depth_from_image(&image("16UC1", 2, 2, 6, big, rows(big))).unwrap();
            assert_eq!(d.at(Pixel::new(0, 0)), Some(1.5));
            assert_eq!(d.at(Pixel::new(1, 0)), None);
            assert_eq!(d.at(Pixel::new(0, 1)), Some(0.25));
            assert_eq!(d.at(Pixel::new(1, 1)), Some(65.535));
        }
    }

    #[test]
    fn float_metres_with_nan_and_infinities_invalid() {
        let values = [2.25f32, f32::NAN, f32::INFINITY, f32::NEG_INFINITY];
        let data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        let d = depth_from_image(&image("32FC1", 4, 1, 16, false, data)).unwrap();
        assert_eq!(d.at(Pixel::new(0, 0)), Some(2.25));
        assert_eq!(d.valid_count(), 1);
    }

    #[test]
    fn short_data_and_other_encodings_are_refused_with_the_reason() {
        let e = depth_from_image(&image("16UC1", 4, 4, 8, false, vec![0; 31])).unwrap_err();
        assert!(e.contains("needs step >= 8 and 32 bytes"), "{e}");
        let e = depth_from_image(&image("16UC1", 4, 4, 6, false, vec![0; 64])).unwrap_err();
        assert!(e.contains("step >= 8"), "{e}");
        let e = depth_from_image(&image("rgb8", 1, 1, 3, false, vec![0; 3])).unwrap_err();
        assert!(e.contains("unsupported depth encoding \"rgb8\""), "{e}");
    }

    #[test]
    fn published_depth_reads_back_to_the_millimetre() {
        let size = ImageSize::new(3, 2);
        let depth = DepthImage::from_metres(size, vec![0.5, 1.2345, f32::NAN, 3.0, 70.0, 0.02]).unwrap();
        let back = depth_from_image(&depth_to_image(Header::default(), &depth)).unwrap();
        assert_eq!(back.to_millimetres(), depth.to_millimetres());
        assert!((back.at(Pixel::new(1, 0)).unwrap() - 1.235).abs() < 1e-6);
        assert_eq!(back.at(Pixel::new(1, 1)), None, "beyond 16-bit millimetres");
    }
}
