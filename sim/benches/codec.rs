//! Point codecs on simulated radar frames: wire size against raw float32 (goal ≥ 3× smaller,
//! ≤ 1 mm position error) and encode + decode time for a typical 150-point frame
//! (goal ≤ 20 µs). Sizes are printed once, over many frames, before the timings.

use cpml_proto::codec::{decode, encode, RadarPoint};
use cpml_proto::v1::PointCodec;
use cpml_sim::{Session, SessionSpec};
use cpml_world::{Layout, Scenario};
use criterion::{black_box, criterion_group, criterion_main, Criterion};

const CODECS: [(PointCodec, &str); 3] = [
    (PointCodec::RawF32, "raw_f32"),
    (PointCodec::QuantDeltaLz4, "quant_delta_lz4"),
    (PointCodec::QuantDeltaRice, "quant_delta_rice"),
];

/// Largest coordinate error after a round trip, matching points by their quantised position.
fn max_position_error_m(points: &[RadarPoint], codec: PointCodec) -> f32 {
    let back = decode(&encode(points, codec).unwrap(), codec as i32, points.len()).unwrap();
    let key = |p: &RadarPoint| [p.x_m, p.y_m, p.z_m].map(|v| (f64::from(v) * 1000.0).round() as i64);
    let mut a: Vec<_> = points.iter().map(|p| (key(p), *p)).collect();
    let mut b: Vec<_> = back.iter().map(|p| (key(p), *p)).collect();
    a.sort_by_key(|x| x.0);
    b.sort_by_key(|x| x.0);
    a.iter()
        .zip(&b)
        .map(|((_, p), (_, q))| (p.x_m - q.x_m).abs().max((p.y_m - q.y_m).abs()).max((p.z_m - q.z_m).abs()))
        .fold(0.0, f32::max)
}

fn bench(c: &mut Criterion) {
    let session =
        Session::new(SessionSpec::new(Layout::load("layout1").unwrap(), Scenario::HorizontalDiagonal, 1)).unwrap();
    let frames: Vec<Vec<RadarPoint>> =
        (0..1800).map(|k| session.radar_frame(1 + (k % 2) as u32, k).detections.points).collect();
    let points: usize = frames.iter().map(Vec::len).sum();
    let raw_bytes: usize = frames.iter().map(|f| encode(f, PointCodec::RawF32).unwrap().len()).sum();
    println!(
        "{} simulated frames, {:.1} points per frame on average",
        frames.len(),
        points as f64 / frames.len() as f64
    );
    for (codec, name) in CODECS {
        let bytes: usize = frames.iter().map(|f| encode(f, codec).unwrap().len()).sum();
        let err = frames.iter().map(|f| max_position_error_m(f, codec)).fold(0.0, f32::max);
        println!(
            "{name:>17}: {:.2} B/point, {:.2}x smaller than raw f32, max position error {:.3} mm",
            bytes as f64 / points as f64,
            raw_bytes as f64 / bytes as f64,
            err * 1000.0
        );
    }
    // a typical frame: the first one with 145..=155 points
    let typical = frames.iter().find(|f| (145..=155).contains(&f.len())).expect("a typical frame");
    for (codec, name) in CODECS {
        let bytes = encode(typical, codec).unwrap().len();
        println!("typical {}-point frame, {name}: {bytes} B", typical.len());
        c.bench_function(&format!("codec/{name}/encode+decode/{}", typical.len()), |b| {
            b.iter(|| {
                let bytes = encode(black_box(typical), codec).unwrap();
                black_box(decode(&bytes, codec as i32, typical.len()).unwrap())
            })
        });
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
