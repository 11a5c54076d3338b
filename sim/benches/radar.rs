//! Simulator speed: one radar frame (goal ≤ 100 µs median), one pose sample.

use cpml_sim::{Session, SessionSpec};
use cpml_world::{Layout, Scenario};
use criterion::{black_box, criterion_group, criterion_main, Criterion};

fn bench(c: &mut Criterion) {
    let session =
        Session::new(SessionSpec::new(Layout::load("layout1").unwrap(), Scenario::HorizontalDiagonal, 1)).unwrap();
    let mut k = 0u64;
    c.bench_function("radar_frame/layout1", |b| {
        b.iter(|| {
            k = (k + 1) % 9000;
            black_box(session.radar_frame(1 + (k % 2) as u32, k))
        })
    });
    c.bench_function("pose_sample", |b| {
        b.iter(|| {
            k = (k + 1) % 9000;
            black_box(session.pose_sample(1, k))
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
