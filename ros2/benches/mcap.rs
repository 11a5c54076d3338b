//! MCAP export and import of a 20 s two-robot recording (simulated radar frames at 30 Hz and
//! poses at 200 Hz per robot, 30 occupancy frames a second of 300 voxels): time per run, and
//! the file sizes (printed once).

use std::path::{Path, PathBuf};
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};

use cpml_proto::keys::Keys;
use cpml_proto::v1::PointCodec;
use cpml_proto::wire;
use cpml_recording::{Direction, Record, Recorder};
use cpml_ros2::export::{export, ExportOptions};
use cpml_ros2::import::{import, ImportOptions, RobotTopics};
use cpml_sim::{ClockModel, Event, MessageBuilder, Session, SessionSpec};
use cpml_world::{Layout, Scenario};

const SECONDS: f64 = 20.0;

fn recording(path: &Path) -> u64 {
    let session =
        Session::new(SessionSpec::new(Layout::load("layout1").unwrap(), Scenario::HorizontalDiagonal, 2)).unwrap();
    let keys = Keys::default();
    let build = MessageBuilder { session: &session, clock: ClockModel::default(), epoch_unix_ns: 0, run_id: 7 };
    let mut records = Vec::new();
    for id in [1, 2] {
        let (mut rs, mut ps) = (0, 0);
        for (t, e) in session.timeline(id, 0.0, SECONDS) {
            let at = (t * 1e9) as i64 + 300_000;
            let (key, bytes) = match e {
                Event::Radar(k) => {
                    rs += 1;
                    (keys.radar(id), wire::encode(&build.radar(id, k, rs, PointCodec::QuantDeltaRice).unwrap()))
                }
                Event::Pose(k) => {
                    ps += 1;
                    (keys.pose(id), wire::encode(&build.pose(id, k, ps)))
                }
            };
            records.push(Record { direction: Direction::Received, time_ns: at, key, payload: bytes });
        }
    }
    let robots: &[u32] = &[1, 2];
    for k in 0..(SECONDS * 30.0) as i64 {
        let t_s = k as f64 / 30.0;
        let voxels: Vec<_> = (0..300).map(|i| ([i % 40, (i / 40) + (k % 7) as i32, 3], 0.8, robots)).collect();
        let frame = occupancy_map::map::testing::frame(t_s, &voxels);
        let at = (t_s * 1e9) as i64 + 20_000_000;
        records.push(Record {
            direction: Direction::Published,
            time_ns: at,
            key: keys.occupancy_frame(),
            payload: wire::encode(&frame),
        });
    }
    records.sort_by_key(|r| r.time_ns);
    let _ = std::fs::remove_file(path);
    let mut recorder = Recorder::open(path).unwrap();
    for r in &records {
        recorder.append(r).unwrap();
    }
    records.len() as u64
}

fn temp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("cpml-mcap-bench-{}-{name}", std::process::id()))
}

fn bench(c: &mut Criterion) {
    let (rec, mcap, back) = (temp("run.cpmlrec"), temp("run.mcap"), temp("back.cpmlrec"));
    let n = recording(&rec);
    let options = ExportOptions::default();
    let summary = export(&rec, &mcap, &options, |_| {}).unwrap();
    let robots = [1u32, 2]
        .map(|r| RobotTopics {
            robot: r,
            radar_topic: format!("/robot{r}/radar/points"),
            pose_topic: format!("/robot{r}/pose"),
            mount: None,
        })
        .to_vec();
    let import_options = ImportOptions { robots, keys: Keys::default(), codec: PointCodec::RawF32 };
    let _ = std::fs::remove_file(&back);
    import(&mcap, &back, &import_options).unwrap();
    let size = |p: &Path| std::fs::metadata(p).unwrap().len();
    println!(
        "{SECONDS} s, {n} records: recording {} B, MCAP (zstd) {} B, imported recording {} B",
        size(&rec),
        summary.bytes,
        size(&back)
    );
    let mut group = c.benchmark_group("mcap_20s_two_robots");
    group.sample_size(10).measurement_time(Duration::from_secs(20));
    group.bench_function("export_zstd", |b| b.iter(|| export(&rec, &mcap, &options, |_| {}).unwrap()));
    let uncompressed = ExportOptions { compression: None, ..ExportOptions::default() };
    group.bench_function("export_uncompressed", |b| b.iter(|| export(&rec, &mcap, &uncompressed, |_| {}).unwrap()));
    export(&rec, &mcap, &options, |_| {}).unwrap();
    group.bench_function("import", |b| {
        b.iter(|| {
            let _ = std::fs::remove_file(&back);
            import(&mcap, &back, &import_options).unwrap()
        })
    });
    group.finish();
    for p in [rec, mcap, back] {
        let _ = std::fs::remove_file(p);
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
