//! Map update and query costs at the sizes the server sees: a 500-voxel frame into a map of
//! a few thousand voxels, a point query, a 10 m × 10 m box, the whole map, a 2-D grid.

use criterion::{black_box, criterion_group, criterion_main, BatchSize, Criterion};

use cpml_proto::v1;
use occupancy_map::query::{answer, MapQuery};
use occupancy_map::{MapConfig, OccupancyMap};

/// A frame of `n` voxels scattered over a 10 m × 10 m × 2 m arena (seeded LCG, no deps).
fn frame(t_s: f64, n: usize, seed: u64) -> v1::OccupancyFrame {
    let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    let mut next = |m: u64| {
        s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((s >> 33) % m) as i32
    };
    let robots: [&[u32]; 2] = [&[1], &[2]];
    let voxels: Vec<_> = (0..n)
        .map(|_| ([next(100), next(100), next(20)], next(1000) as f32 / 1000.0, robots[next(2) as usize]))
        .collect();
    occupancy_map::map::testing::frame(t_s, &voxels)
}

fn filled_map() -> OccupancyMap {
    let mut map = OccupancyMap::new(MapConfig::default(), 0.1).unwrap();
    for k in 0..20 {
        map.integrate(&frame(f64::from(k) * 0.1, 500, k as u64)).unwrap();
    }
    map
}

fn query(map: &OccupancyMap, params: &[(&str, &str)]) -> MapQuery {
    MapQuery::parse(params.iter().copied(), map).unwrap()
}

fn bench(c: &mut Criterion) {
    let map = filled_map();
    println!("map of {} voxels after 20 frames of 500", map.len());
    let next = frame(2.1, 500, 99);
    c.bench_function("map_update_500_voxels", |b| {
        b.iter_batched(|| map.clone(), |mut m| m.integrate(black_box(&next)).unwrap(), BatchSize::LargeInput)
    });
    let point = query(&map, &[("point", "5.05,5.05,0.55")]);
    c.bench_function("query_point", |b| b.iter(|| answer(&map, black_box(&point), 3_000_000_000).unwrap()));
    let boxed = query(&map, &[("box", "0,0,0,10,10,2"), ("min_p", "0")]);
    c.bench_function("query_box_10x10m", |b| b.iter(|| answer(&map, black_box(&boxed), 3_000_000_000).unwrap()));
    let whole = query(&map, &[]);
    c.bench_function("query_whole_map", |b| b.iter(|| answer(&map, black_box(&whole), 3_000_000_000).unwrap()));
    let grid = query(&map, &[("grid", "0.1")]);
    c.bench_function("query_grid_0.1m", |b| b.iter(|| answer(&map, black_box(&grid), 3_000_000_000).unwrap()));
    let encoded = |q: &MapQuery| prost::Message::encoded_len(&answer(&map, q, 0).unwrap());
    println!("reply bytes: point {}, box {}, grid {}", encoded(&point), encoded(&boxed), encoded(&grid));
}

criterion_group!(benches, bench);
criterion_main!(benches);
