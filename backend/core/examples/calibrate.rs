use mnav_core::synthetic::*;
use mnav_core::*;
fn main() {
    let mut spec = SceneSpec::paper_scale(639);
    spec.matches_per_pair = 208;
    let scene = synthetic_teach_run(&spec);
    let mut tms = Vec::new();
    let mut djs = Vec::new();
    for _ in 0..20 {
        let (map, tm) = PixelMap::build_timed(&scene.run, &BuildOptions::default()).unwrap();
        let t = std::time::Instant::now();
        let costs = map.plan(&scene.goal, Some(&scene.run.pointmaps[638])).unwrap();
        djs.push(t.elapsed().as_secs_f64());
        tms.push(tm);
        assert!(costs.reachable_count() > 0);
        if tms.len() == 1 { println!("nodes {} edges {}", map.node_count(), map.edge_count()); }
    }
    let med = |mut v: Vec<f64>| { v.sort_by(f64::total_cmp); v[v.len()/2] };
    println!("nodes {:.4} intra {:.4} csr {:.4} dijkstra {:.4}", med(tms.iter().map(|t| t.nodes).collect()), med(tms.iter().map(|t| t.intra).collect()), med(tms.iter().map(|t| t.csr).collect()), med(djs));
}
