//! Property tests for the point codecs and message decoding.

use cpml_proto::codec::{decode, encode, quantisation_steps, RadarPoint};
use cpml_proto::v1::PointCodec;
use cpml_proto::{wire, MAX_POINTS};
use proptest::prelude::*;

fn point() -> impl Strategy<Value = RadarPoint> {
    (-100.0f32..100.0, -100.0f32..100.0, -20.0f32..20.0, -50.0f32..50.0, -20.0f32..80.0, 0.0f32..120.0).prop_map(
        |(x_m, y_m, z_m, doppler_mps, snr_db, noise_db)| RadarPoint { x_m, y_m, z_m, doppler_mps, snr_db, noise_db },
    )
}

fn frame() -> impl Strategy<Value = Vec<RadarPoint>> {
    prop_oneof![
        Just(Vec::new()),
        prop::collection::vec(point(), MAX_POINTS..=MAX_POINTS),
        prop::collection::vec(point(), 0..=MAX_POINTS),
    ]
}

fn values(p: &RadarPoint) -> [f32; 6] {
    [p.x_m, p.y_m, p.z_m, p.doppler_mps, p.snr_db, p.noise_db]
}

/// Quantised integer tuple of a point, the codec's sort key domain.
fn quantised(p: &RadarPoint) -> [i64; 6] {
    let steps = quantisation_steps();
    let v = values(p);
    std::array::from_fn(|k| (f64::from(v[k]) / steps[k]).round() as i64)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]

    #[test]
    fn quantised_round_trip_stays_within_half_a_step(points in frame(), rice in any::<bool>()) {
        let codec = if rice { PointCodec::QuantDeltaRice } else { PointCodec::QuantDeltaLz4 };
        let bytes = encode(&points, codec).unwrap();
        let back = decode(&bytes, codec as i32, points.len()).unwrap();
        prop_assert_eq!(back.len(), points.len());
        // the codec reorders; compare both sides sorted by their quantised values
        let mut orig: Vec<_> = points.iter().map(|p| (quantised(p), *p)).collect();
        let mut got: Vec<_> = back.iter().map(|p| (quantised(p), *p)).collect();
        orig.sort_by_key(|(q, _)| *q);
        got.sort_by_key(|(q, _)| *q);
        let steps = quantisation_steps();
        for ((qa, a), (qb, b)) in orig.iter().zip(&got) {
            prop_assert_eq!(qa, qb);
            let (va, vb) = (values(a), values(b));
            for k in 0..6 {
                let err = f64::from((va[k] - vb[k]).abs());
                let bound = steps[k] / 2.0 + 1e-5 * f64::from(va[k].abs()) + 1e-6;
                prop_assert!(err <= bound, "field {} error {} > {}", k, err, bound);
            }
        }
    }

    #[test]
    fn raw_round_trip_is_exact_and_ordered(points in frame()) {
        let bytes = encode(&points, PointCodec::RawF32).unwrap();
        prop_assert_eq!(bytes.len(), points.len() * 24);
        prop_assert_eq!(decode(&bytes, PointCodec::RawF32 as i32, points.len()).unwrap(), points);
    }

    #[test]
    fn hostile_payloads_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..4096), count in 0usize..2_000_000, codec in -1i32..5) {
        let _ = decode(&bytes, codec, count);
    }

    #[test]
    fn corrupted_valid_payloads_never_panic(points in frame(), flips in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..8), cut in any::<prop::sample::Index>(), rice in any::<bool>()) {
        let codec = if rice { PointCodec::QuantDeltaRice } else { PointCodec::QuantDeltaLz4 };
        let mut bytes = encode(&points, codec).unwrap();
        for (at, v) in flips {
            let i = at.index(bytes.len());
            bytes[i] ^= v;
        }
        let _ = decode(&bytes, codec as i32, points.len());
        let keep = cut.index(bytes.len() + 1);
        let _ = decode(&bytes[..keep], codec as i32, points.len());
    }

    #[test]
    fn hostile_messages_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..2048)) {
        let _ = wire::decode_radar_frame(&bytes);
        let _ = wire::decode_pose(&bytes);
        let _ = wire::decode_clock_request(&bytes);
        let _ = wire::decode_clock_response(&bytes);
    }

    #[test]
    fn radar_frames_round_trip_through_protobuf(points in frame(), robot in 1u32..100, seq in any::<u64>(), ts in any::<i64>()) {
        let f = wire::radar_frame(wire::header(robot, seq, ts), None, 7, &points, PointCodec::QuantDeltaLz4).unwrap();
        let (back, pts) = wire::decode_radar_frame(&wire::encode(&f)).unwrap();
        prop_assert_eq!(back, f);
        prop_assert_eq!(pts.len(), points.len());
    }
}

#[test]
fn typical_frame_is_three_times_smaller_than_raw() {
    // surfaces like a radar sees them: five faces at 1.5–9 m
    let points: Vec<RadarPoint> = (0..150)
        .map(|i| {
            let face = (i % 5) as f32;
            let t = i as f32 / 150.0;
            let range = 1.5 + face * 1.8 + t * 0.5;
            let az = (face * 23.0 - 46.0 + t * 10.0).to_radians();
            RadarPoint {
                x_m: range * az.cos(),
                y_m: range * az.sin(),
                z_m: (i % 9) as f32 * 0.1 - 0.2,
                doppler_mps: -0.4 * az.cos(),
                snr_db: 8.0 + (i % 25) as f32,
                noise_db: 50.0 + (i % 3) as f32 * 0.4,
            }
        })
        .collect();
    let raw = encode(&points, PointCodec::RawF32).unwrap().len();
    let quant = encode(&points, PointCodec::QuantDeltaRice).unwrap().len();
    assert!(raw >= 3 * quant, "raw {raw} B vs quantised {quant} B");
}
