use mnav_sim::house::*;
use mnav_sim::render::*;
fn main() {
    let scene = procedural_house(3, HouseSize::Medium);
    println!("boxes {}", scene.boxes.len());
    let cam = CameraSpec::default();
    let mut r = Renderer::new();
    let mut frame = Frame::default();
    let poses: Vec<Pose2> = (0..400)
        .map(|i| Pose2 {
            x: 1.0 + (i % 40) as f32 * 0.3,
            z: 1.0 + (i / 40) as f32 * 1.4,
            yaw: i as f32 * 0.7,
        })
        .filter(|p| scene.is_free(p.position(), 0.2, 0.5))
        .collect();
    let t = std::time::Instant::now();
    for p in &poses {
        r.render(&scene, &cam, p, &mut frame);
    }
    let s = t.elapsed().as_secs_f64();
    println!("{} frames {:.1} fps", poses.len(), poses.len() as f64 / s);
    for (k, p) in poses.iter().step_by(60).enumerate() {
        r.render(&scene, &cam, p, &mut frame);
        image::save_buffer(
            format!("/tmp/frame{k}.png"),
            &frame.rgb,
            frame.width,
            frame.height,
            image::ExtendedColorType::Rgb8,
        )
        .unwrap();
    }
}
