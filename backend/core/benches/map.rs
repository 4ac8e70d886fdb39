//! Criterion benchmarks of the map pipeline at the paper's largest scale (Table III, 639 frames)
//! and of the dense WayPixel costmap (Eq. 5). `mast3r-nav bench map` prints the full table.

use criterion::{Criterion, criterion_group, criterion_main};
use mnav_core::synthetic::{SceneSpec, costed_query, synthetic_teach_run};
use mnav_core::{BuildOptions, ImageSize, IntraStrategy, PixelMap, dense_costmap, plan::dijkstra};

fn pipeline(c: &mut Criterion) {
    let mut spec = SceneSpec::paper_scale(639);
    spec.matches_per_pair = 208;
    let scene = synthetic_teach_run(&spec);
    let goal_pm = &scene.run.pointmaps[scene.goal.frame as usize];
    let mut group = c.benchmark_group("map_639_frames");
    group.sample_size(20);
    group.bench_function("build_emst", |b| {
        b.iter(|| PixelMap::build(&scene.run, &BuildOptions::default()))
    });
    let map = PixelMap::build(&scene.run, &BuildOptions::default()).expect("build");
    let sources = mnav_core::GoalSources::resolve(&map, &scene.goal, Some(goal_pm)).expect("goal");
    group.bench_function("dijkstra", |b| b.iter(|| dijkstra(map.graph(), &sources.nodes)));
    group.bench_function("save_bytes", |b| b.iter(|| map.to_bytes("")));
    group.finish();

    let mut spec = SceneSpec::paper_scale(62);
    spec.matches_per_pair = 670;
    let table2 = synthetic_teach_run(&spec);
    let mut group = c.benchmark_group("table2_24k_nodes");
    group.sample_size(10);
    for intra in IntraStrategy::ALL {
        let options = BuildOptions {
            intra,
            ..BuildOptions::default()
        };
        group.bench_function(intra.name(), |b| {
            b.iter(|| PixelMap::build(&table2.run, &options))
        });
    }
    group.finish();

    let costs = map.plan(&scene.goal, Some(goal_pm)).expect("plan");
    let mut group = c.benchmark_group("dense_costmap");
    for (w, h) in [(320, 240), (512, 384)] {
        let (query, sources) = costed_query(&scene, &map, &costs, ImageSize::new(w, h), 300, 2000);
        group.bench_function(format!("{w}x{h}_{}_matched", sources.len()), |b| {
            b.iter(|| dense_costmap(&query.pointmap, &sources))
        });
    }
    group.finish();
}

criterion_group!(benches, pipeline);
criterion_main!(benches);
