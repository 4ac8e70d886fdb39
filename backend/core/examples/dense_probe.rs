use mnav_core::costmap::*;
use mnav_core::synthetic::*;
use mnav_core::*;
fn main() {
    let mut spec = SceneSpec::paper_scale(639);
    spec.matches_per_pair = 208;
    let scene = synthetic_teach_run(&spec);
    let map = PixelMap::build(&scene.run, &BuildOptions::default()).unwrap();
    let costs = map.plan(&scene.goal, Some(&scene.run.pointmaps[638])).unwrap();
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
        // dominance count
        let n = points.len();
        let mut dominated = 0;
        for j in 0..n {
            if (0..n).any(|i| {
                i != j && cs[i] + geometry::distance(&points[i], &points[j]) < cs[j] * (1.0 - 1e-5) - 1e-6
            }) {
                dominated += 1;
            }
        }
        let sources = CostSources::new(&points, &cs);
        let t = std::time::Instant::now();
        let mut d = dense_costmap(&query.pointmap, &sources);
        for _ in 0..20 {
            d = dense_costmap(&query.pointmap, &sources);
        }
        let mut hist = [0usize; 5];
        let deltas = [0.001f32, 0.01, 0.05, 0.1, 0.3];
        let mut npx = 0;
        for (i, u) in query.pointmap.points().iter().enumerate().step_by(100000) {
            if d.costs[i].is_infinite() {
                continue;
            }
            npx += 1;
            let best = d.costs[i];
            for (k, del) in deltas.iter().enumerate() {
                hist[k] += points
                    .iter()
                    .zip(&cs)
                    .filter(|(m, c)| geometry::distance(u, m) + **c <= best + del)
                    .count();
            }
        }
        println!(
            "near-tie counts per pixel for deltas {:?}: {:?}",
            deltas,
            hist.iter().map(|h| *h as f64 / npx as f64).collect::<Vec<_>>()
        );
        println!(
            "near {near} sources {} dominated {dominated} cost range {:?} dense {:.3} ms (per run) finite {}",
            sources.len(),
            cs.iter()
                .cloned()
                .fold((f32::INFINITY, 0.0f32), |a, c| (a.0.min(c), a.1.max(c))),
            t.elapsed().as_secs_f64() * 1e3 / 21.0,
            d.costs.iter().filter(|c| c.is_finite()).count()
        );
    }
}
#[allow(dead_code)]
fn ties() {}
