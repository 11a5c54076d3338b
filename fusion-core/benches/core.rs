//! Perception-core speed against the thesis's Python figures (graph conversion 16 ms,
//! preprocessing 20 ms per cycle): a T3 graph at the 500-node cap (goal ≤ 1 ms median) and a
//! full preprocessing cycle for two robots from wire bytes (goal ≤ 2 ms median).

use std::time::{Duration, Instant};

use cpml_proto::v1::PointCodec;
use cpml_proto::wire;
use cpml_sim::{ClockModel, Event, MessageBuilder, Session, SessionSpec};
use cpml_world::{Layout, Scenario};
use criterion::{black_box, criterion_group, criterion_main, Criterion};
use fusion_core::clock_sync::Exchange;
use fusion_core::graph::{GraphBuilder, GraphConfig, LabelledPoint};
use fusion_core::labels::Class;
use fusion_core::server::{FusionServer, ServerConfig};
use nalgebra::Point3;
use rand::{Rng, SeedableRng};

fn frame(rng: &mut impl Rng, voxels: usize) -> Vec<LabelledPoint> {
    // `voxels` distinct voxels, 1–3 points each, both robots
    (0..voxels)
        .flat_map(|v| {
            let (x, y) = ((v % 40) as f32 * 0.3 - 6.0, (v / 40) as f32 * 0.3 - 3.0);
            let n = rng.random_range(1..=3);
            (0..n)
                .map(|_| LabelledPoint {
                    global: Point3::new(
                        x + rng.random_range(0.0..0.09),
                        y + rng.random_range(0.0..0.09),
                        rng.random_range(0.1..0.19),
                    ),
                    robot_slot: rng.random_range(0..2),
                    class: if rng.random::<bool>() { Class::Workstation } else { Class::Unknown },
                })
                .collect::<Vec<_>>()
        })
        .collect()
}

fn graphs(c: &mut Criterion) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let frames: Vec<_> = (0..3).map(|_| frame(&mut rng, 200)).collect();
    let mut builder = GraphBuilder::new(GraphConfig { window: 3, ..Default::default() }, 2);
    builder.push_frame(&frames[0]);
    builder.push_frame(&frames[1]);
    let g = builder.clone().push_frame(&frames[2]);
    println!(
        "T3 graph: {} nodes ({} current), {} features, {} edges",
        g.nodes(),
        g.current_nodes,
        g.num_features,
        g.edges()
    );
    c.bench_function("graph/t3_500_nodes/online_cycle", |b| {
        b.iter_batched(
            || builder.clone(),
            |mut bld| black_box(bld.push_frame(&frames[2])),
            criterion::BatchSize::SmallInput,
        )
    });
    c.bench_function("graph/t3_500_nodes/with_edge_index", |b| {
        b.iter_batched(
            || builder.clone(),
            |mut bld| {
                let g = bld.push_frame(&frames[2]);
                black_box(g.edge_index().len())
            },
            criterion::BatchSize::SmallInput,
        )
    });
}

/// Wire messages of one robot in capture order: (server arrival time, robot, radar?, bytes).
fn messages(session: &Session, clock: ClockModel, id: u32, seconds: f64) -> Vec<(i64, u32, bool, Vec<u8>)> {
    let build = MessageBuilder { session, clock, epoch_unix_ns: 0, run_id: 0 };
    let (mut rs, mut ps) = (0, 0);
    session
        .timeline(id, 0.0, seconds)
        .map(|(t, e)| {
            let at = (t * 1e9) as i64 + 300_000;
            match e {
                Event::Radar(k) => {
                    rs += 1;
                    (at, id, true, wire::encode(&build.radar(id, k, rs - 1, PointCodec::QuantDeltaRice).unwrap()))
                }
                Event::Pose(k) => {
                    ps += 1;
                    (at, id, false, wire::encode(&build.pose(id, k, ps - 1)))
                }
            }
        })
        .collect()
}

fn cycles(c: &mut Criterion) {
    let session =
        Session::new(SessionSpec::new(Layout::load("layout1").unwrap(), Scenario::HorizontalDiagonal, 2)).unwrap();
    let clock = ClockModel::default();
    let mut all: Vec<(i64, u32, bool, Vec<u8>)> =
        session.robot_ids().flat_map(|id| messages(&session, clock, id, 30.0)).collect();
    all.sort_by_key(|m| m.0);
    let fresh = || {
        let mut s = FusionServer::new(ServerConfig::new(session.spec().layout.clone(), vec![1, 2])).unwrap();
        for r in [1, 2] {
            s.handle_clock_exchange(r, 0, Exchange { t1: 0, t2: 1, t3: 2, t4: 3 });
        }
        s
    };
    let mut points = 0usize;
    let mut n_cycles = 0usize;
    {
        let mut s = fresh();
        for (at, robot, radar, bytes) in &all {
            if *radar {
                s.handle_radar(*at, Some(*robot), bytes).unwrap();
            } else {
                s.handle_pose(*at, Some(*robot), bytes).unwrap();
            }
            while let Some(cy) = s.poll_cycle(&mut ()) {
                points += cy.sources.iter().map(|s| s.points).sum::<usize>();
                n_cycles += 1;
            }
        }
    }
    println!("{n_cycles} cycles over 30 s, {:.1} points per cycle (both robots)", points as f64 / n_cycles as f64);
    c.bench_function("cycle/two_robots/decode+sync+transform+filters+labels+graph", |b| {
        b.iter_custom(|iters| {
            let mut total = Duration::ZERO;
            let mut done = 0u64;
            while done < iters {
                let mut s = fresh();
                let start = Instant::now();
                let mut produced = 0u64;
                for (at, robot, radar, bytes) in &all {
                    if *radar {
                        let _ = s.handle_radar(*at, Some(*robot), bytes);
                    } else {
                        let _ = s.handle_pose(*at, Some(*robot), bytes);
                    }
                    while let Some(cy) = s.poll_cycle(&mut ()) {
                        black_box(&cy);
                        produced += 1;
                    }
                    if done + produced >= iters {
                        break;
                    }
                }
                total += start.elapsed();
                done += produced.max(1);
            }
            total
        })
    });
}

criterion_group!(benches, graphs, cycles);
criterion_main!(benches);
