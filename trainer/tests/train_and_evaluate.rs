//! Training on a small real dataset (simulated sessions through the fusion core), the report
//! and checkpoint it leaves, and evaluation of the result.

use candle_core::Device;
use dataset::builder::{build, BuildOptions};
use dataset::protocol::{Protocol, Split};
use gnn::{Arch, Model, ModelSpec};
use trainer::data::{load_split, FeatureView};
use trainer::evaluate::{
    all_occupied, density_threshold, evaluate_model, neighbourhood_points, point_threshold, tune_density_threshold,
    tune_point_threshold,
};
use trainer::fit::{predict, train, Progress, TrainConfig};

fn small_dataset(dir: &std::path::Path) {
    let protocol = Protocol::from_toml(
        "name = 'mini'\nseconds = 3.0\n\
         [[session]]\nid = 'a'\nlayout = 'layout1'\nscenario = 'horizontal'\nseed = 1\nsplit = 'train'\n\
         [[session]]\nid = 'b'\nlayout = 'layout2'\nscenario = 'random'\nseed = 2\nsplit = 'train'\n\
         [[session]]\nid = 'c'\nlayout = 'layout1'\nscenario = 'random'\nseed = 3\nsplit = 'validation'\nseconds = 2.0\n\
         [[session]]\nid = 'd'\nlayout = 'generated:5'\nscenario = 'horizontal'\nseed = 4\nsplit = 'test'\nseconds = 2.0\n",
        "mini",
    )
    .unwrap();
    build(
        &BuildOptions {
            protocol,
            window: 1,
            seconds: None,
            out: dir.to_path_buf(),
            features: Default::default(),
            robots: None,
        },
        |_| {},
    )
    .unwrap();
}

#[test]
fn training_learns_checkpoints_and_evaluates() {
    let dir = std::env::temp_dir().join(format!("cpml-trainer-{}", std::process::id()));
    small_dataset(&dir.join("data"));
    let train_data = load_split(&dir.join("data"), Split::Train, FeatureView::Full).unwrap();
    let val_data = load_split(&dir.join("data"), Split::Validation, FeatureView::Full).unwrap();
    let test_data = load_split(&dir.join("data"), Split::Test, FeatureView::Full).unwrap();
    assert!(train_data.samples.len() > 100, "{} training graphs", train_data.samples.len());

    // the GATv2 also in two shards side by side: it learns too, and a run repeats itself
    for (arch, residual, shards) in
        [(Arch::VoxelMlp, false, 1), (Arch::StandardGatv2, true, 1), (Arch::StandardGatv2, true, 2)]
    {
        let spec = ModelSpec::new(arch, 1).unwrap().with_residual(residual).unwrap();
        let mut config = TrainConfig::defaults(spec, FeatureView::Full, 7);
        config.shards = shards;
        config.max_epochs = 4;
        config.batch_graphs = 8;
        config.epoch_graphs = Some(96);
        let path = dir.join(format!("{arch}-{shards}.safetensors"));
        let (mut epochs, mut steps) = (0, 0);
        let report = train(&config, &train_data, &val_data, &path, |p| match p {
            Progress::EpochStart { .. } => epochs += 1,
            Progress::Step(l) => {
                assert!(l.is_finite());
                steps += 1
            }
            Progress::Epoch(_) => {}
        })
        .unwrap();
        assert_eq!((epochs, steps), (4, 4 * 12));
        let h = &report.history;
        assert!(h.last().unwrap().train_loss < h[0].train_loss, "{arch}: training loss by epoch {h:?}");
        assert_eq!(report.best_val_loss, h.iter().map(|e| e.val_loss).fold(f64::INFINITY, f64::min));
        assert!(report.threshold > 0.0 && report.threshold < 1.0);
        assert!(report.validation.f1 > 0.5, "{arch}: validation F1 {}", report.validation.f1);

        // the checkpoint is the best epoch's model, with its threshold, and reloads exactly
        // the file says what it is: it loads without being told, and refuses a wrong claim
        let model = Model::load(&path, None, &Device::Cpu).unwrap();
        assert_eq!(model.spec(), spec);
        let file = model.file_spec();
        assert_eq!(
            (file.in_features, file.input_norm, file.spec.edges),
            (spec.in_features(), true, gnn::Edges::Complete)
        );
        let other =
            gnn::ModelSpec::new(if arch == Arch::Ecc { Arch::VoxelMlp } else { Arch::Ecc }, spec.window).unwrap();
        let e = Model::load(&path, Some(other), &Device::Cpu).unwrap_err().to_string();
        assert!(e.contains("the file is") && e.contains("not"), "{e}");
        assert_eq!(model.decision_threshold() as f32, report.threshold as f32);
        let a = predict(&model, &val_data.samples, 32, &Device::Cpu).unwrap();
        let b = predict(&model, &val_data.samples, 5, &Device::Cpu).unwrap();
        for (x, y) in a.iter().flatten().zip(b.iter().flatten()) {
            assert!((x - y).abs() < 1e-4, "batching changed an eval logit: {x} vs {y}");
        }
        let (test, latency) = evaluate_model(&model, &test_data.samples, 10).unwrap();
        assert_eq!(latency.count, 10);
        let c = test.confusion;
        assert_eq!((c.tp + c.fp + c.fn_ + c.tn) as usize, test_data.current_nodes());
        // same seed, same start: a second run's first epoch matches
        let mut again = config.clone();
        again.max_epochs = 1;
        let r2 = train(&again, &train_data, &val_data, &dir.join("again.safetensors"), |_| {}).unwrap();
        assert!(
            (r2.history[0].train_loss - h[0].train_loss).abs() < 1e-3,
            "{} vs {}",
            r2.history[0].train_loss,
            h[0].train_loss
        );
    }

    // the baselines on the same split; the test session's layout is a generated one
    let all = all_occupied(&test_data.samples);
    assert_eq!(all.recall, 1.0);
    assert_eq!((all.halo_false_alarm_rate, all.far_false_alarm_rate), (1.0, 1.0));
    assert!(all.class_recall.values().all(|r| *r == 1.0) && all.class_recall.contains_key("boundary"));
    assert_eq!(all.by_layout.keys().collect::<Vec<_>>(), ["generated"]);
    assert_eq!(all.by_layout["generated"], all.confusion);
    // and its two robots, read from the manifest
    assert_eq!(all.by_robots.keys().collect::<Vec<_>>(), [&2]);
    assert_eq!(all.by_robots[&2], all.confusion);
    let t = tune_point_threshold(&val_data.samples);
    assert!(point_threshold(&test_data.samples, t).f1 > 0.0);
    // the density baseline counts a voxel's own points and its neighbours' within 0.3 m
    let density: Vec<Vec<f32>> = test_data.samples.iter().map(neighbourhood_points).collect();
    for (s, d) in test_data.samples.iter().zip(&density) {
        assert!(s.points.iter().zip(d).all(|(own, around)| around >= own));
    }
    let d = tune_density_threshold(&val_data.samples);
    let dense = density_threshold(&test_data.samples, &density, d);
    assert!(dense.f1 > 0.0 && dense.halo_false_alarm_rate <= 1.0, "{dense:?}");

    // the single-robot view merges the counts and zeroes the collaboration score
    let single = load_split(&dir.join("data"), Split::Test, FeatureView::SingleRobot).unwrap();
    let f = single.manifest.num_features;
    for (s, full) in single.samples.iter().zip(&test_data.samples) {
        for (row, full_row) in s.x.chunks_exact(f).zip(full.x.chunks_exact(f)) {
            assert_eq!((row[14], row[15]), (0.0, 0.0));
            assert_eq!(row[13], full_row[13] + full_row[14]);
        }
    }

    // a T3 model on T1 data is refused, naming the mismatch
    let t3 = TrainConfig::defaults(ModelSpec::new(Arch::StandardGatv2, 3).unwrap(), FeatureView::Full, 1);
    let e = train(&t3, &train_data, &val_data, &dir.join("x.safetensors"), |_| {}).unwrap_err().to_string();
    assert!(e.contains("17 features") && e.contains("window 3"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}
