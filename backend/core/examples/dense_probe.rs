use mnav_core::costmap::*;
use mnav_core::synthetic::*;
use mnav_core::*;
fn main() {
    let mut spec = SceneSpec::paper_scale(639);
    spec.matches_per_pair = 208;
    let scene = synthetic_teach_run(&spec);
    let map = PixelMap::build(&scene.run, &BuildOptions::default()).unwrap();
    let costs = map.plan(&scene.goal, Some(&scene.run.pointmaps[638])).unwrap();
    let runs = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(20usize);
    for near in [100usize, 300, 500] {
        let query = synthetic_query(&scene, near, 0.15, 0.1, ImageSize::new(320, 240), 0, 2000);
        let r = &query.references[0];
        let pixels: Vec<Pixel> = r.matches.iter().map(|m| m.1).collect();
        let bridged = map.bridging_costs(r.frame, &scene.run.pointmaps[r.frame as usize], &pixels, &costs);
        let (points, cs): (Vec<Point3>, Vec<f32>) = r
            .matches
            .iter()
            .zip(&bridged)
            .filter_map(|(m, &c)| query.pointmap.get(m.0).map(|p| (p, c)))
            .unzip();
        let sources = CostSources::new(&points, &cs);
        let d = dense_costmap(&query.pointmap, &sources);
        let t = std::time::Instant::now();
        for _ in 0..runs {
            std::hint::black_box(dense_costmap(&query.pointmap, &sources));
        }
        println!(
            "near {near} sources {} dense {:.3} ms per run, finite {}",
            sources.len(),
            t.elapsed().as_secs_f64() * 1e3 / runs.max(1) as f64,
            d.costs.iter().filter(|c| c.is_finite()).count()
        );
    }
}
