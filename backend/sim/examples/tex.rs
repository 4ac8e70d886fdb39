use mnav_sim::texture::{Look, Texture};
fn main() {
    for look in [
        Look::Smooth,
        Look::Floor,
        Look::Wall,
        Look::Ceiling,
        Look::Furniture,
    ] {
        let t = Texture::new(12345, look);
        let mut acc = 0u64;
        let clk = std::time::Instant::now();
        for rep in 0..20 {
            for i in 0..76800u32 {
                let uv = [
                    (i % 320) as f32 * 0.01 + rep as f32 * 0.001,
                    (i / 320) as f32 * 0.01,
                ];
                let c = t.rgb(uv, true);
                acc += c[0] as u64;
            }
        }
        println!(
            "{look:?}: {:.1} ns/pixel ({acc})",
            clk.elapsed().as_secs_f64() * 1e9 / (20.0 * 76800.0)
        );
    }
}
