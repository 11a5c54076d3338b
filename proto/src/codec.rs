//! Radar point codecs: a compact fixed-point one for the wire and raw float32 for comparison.
//!
//! # `POINT_CODEC_QUANT_DELTA_LZ4`
//!
//! 1. Quantise: positions to 1 mm, Doppler to 1 cm/s, SNR and noise to 0.1 dB (`i32`).
//! 2. Order: sort the points along a 3-D Morton (Z-order) curve of their quantised position, so
//!    neighbours in the stream are neighbours in space and position deltas stay small. A radar
//!    point cloud is a set: the codec does not keep the sender's order, but its own order is
//!    deterministic (ties broken by the remaining fields).
//! 3. Delta: per column (x, y, z, doppler, snr, noise), each value minus the previous point's
//!    value, zig-zag mapped and written as LEB128 varints; columns one after another, which puts
//!    like bytes together for the compressor.
//! 4. Compress the block with LZ4.
//!
//! Payload: `varint(point_count) ‖ varint(block_len) ‖ lz4_block`.
//!
//! Every decoder checks lengths against the declared point count (itself capped at
//! [`MAX_POINTS`]) *before* allocating, checks every value against the codec's range, rejects
//! trailing bytes, and never panics on any input.
//!
//! # `POINT_CODEC_QUANT_DELTA_RICE` (the agents' default)
//!
//! Steps 1–3 as above, but each column of zig-zag deltas is written as a Golomb-Rice code with
//! its own parameter `k` (chosen near log2 of the column mean): `v >> k` in unary, then the low
//! `k` bits; quotients of 24 or more escape to a raw 24-bit value. Byte-aligned varints cost at
//! least one byte per value and 2 bytes for most position deltas, and LZ4 finds little to
//! repeat in noisy coordinates, so this bit-level code is what brings a radar frame below a
//! third of its float32 size. Payload: `varint(point_count) ‖ k × 6 (a byte each) ‖ bits`,
//! LSB first, zero-padded to a byte.
//!
//! # `POINT_CODEC_RAW_F32`
//!
//! 24 bytes a point, six little-endian `f32` in the sender's order.

use crate::v1::PointCodec;
use crate::MAX_POINTS;

/// One radar detection in the sensor frame (X boresight, Y left, Z up).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RadarPoint {
    /// Forward, metres.
    pub x_m: f32,
    /// Left, metres.
    pub y_m: f32,
    /// Up, metres.
    pub z_m: f32,
    /// Radial velocity, m/s; positive when the target moves away from the sensor.
    pub doppler_mps: f32,
    /// Signal-to-noise ratio, dB.
    pub snr_db: f32,
    /// Noise level reported by the sensor, dB.
    pub noise_db: f32,
}

/// Why a set of points could not be encoded or a payload could not be decoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CodecError {
    /// More points than the radar can report.
    #[error("{count} points exceed the limit of {max}")]
    TooManyPoints {
        /// Points given or claimed.
        count: usize,
        /// [`MAX_POINTS`].
        max: usize,
    },
    /// A NaN or infinite value.
    #[error("point {index}: {field} is not finite")]
    NonFinite {
        /// Index of the point.
        index: usize,
        /// Field name.
        field: &'static str,
    },
    /// A value the fixed-point format cannot carry (e.g. a position beyond ±1 km).
    #[error("point {index}: {field} is outside the codec's range")]
    OutOfRange {
        /// Index of the point.
        index: usize,
        /// Field name.
        field: &'static str,
    },
    /// The payload ended early.
    #[error("payload truncated while reading {0}")]
    Truncated(&'static str),
    /// The payload's size does not fit the declared point count.
    #[error("payload length {found} does not fit {expected}")]
    LengthMismatch {
        /// What the declared count implies.
        expected: String,
        /// What was found.
        found: usize,
    },
    /// The payload's own point count differs from the frame's.
    #[error("frame declares {declared} points but the payload holds {found}")]
    CountMismatch {
        /// From the frame.
        declared: usize,
        /// From the payload.
        found: usize,
    },
    /// Structurally invalid content (bad varint, bad LZ4 block, trailing bytes, ...).
    #[error("corrupt payload: {0}")]
    Corrupt(&'static str),
    /// The frame names a codec this build does not implement.
    #[error("unsupported point codec {0}")]
    UnsupportedCodec(i32),
}

const FIELDS: [&str; 6] = ["x_m", "y_m", "z_m", "doppler_mps", "snr_db", "noise_db"];
/// Size of one quantisation step per field, in the field's unit.
const STEP: [f64; 6] = [0.001, 0.001, 0.001, 0.01, 0.1, 0.1];
/// Steps per unit (multiplying is cheaper than dividing on the hot path).
const PER_UNIT: [f64; 6] = [1000.0, 1000.0, 1000.0, 100.0, 10.0, 10.0];
/// Largest magnitude per field in steps: 1 km, 100 m/s, 1000 dB. Keeps every delta within 32 bits.
const LIMIT: [i64; 6] = [1_000_000, 1_000_000, 1_000_000, 10_000, 10_000, 10_000];
/// Largest varint a delta needs: |delta| ≤ 2·10⁶ → zig-zag < 2²² → 4 bytes; allow 5 for slack.
const MAX_VARINT_BYTES: usize = 5;
const RAW_POINT_BYTES: usize = 24;

/// The quantisation step of each field (x, y, z in m; Doppler in m/s; SNR, noise in dB).
pub fn quantisation_steps() -> [f64; 6] {
    STEP
}

fn fields(p: &RadarPoint) -> [f32; 6] {
    [p.x_m, p.y_m, p.z_m, p.doppler_mps, p.snr_db, p.noise_db]
}

fn check_count(count: usize) -> Result<(), CodecError> {
    if count > MAX_POINTS {
        return Err(CodecError::TooManyPoints { count, max: MAX_POINTS });
    }
    Ok(())
}

fn check_finite(index: usize, values: &[f32; 6]) -> Result<(), CodecError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(f) => Err(CodecError::NonFinite { index, field: FIELDS[f] }),
        None => Ok(()),
    }
}

/// Encodes `points` with `codec`. The point count travels in the frame (`RadarFrame.point_count`).
pub fn encode(points: &[RadarPoint], codec: PointCodec) -> Result<Vec<u8>, CodecError> {
    check_count(points.len())?;
    match codec {
        PointCodec::RawF32 => encode_raw(points),
        PointCodec::QuantDeltaLz4 => encode_lz4(points),
        PointCodec::QuantDeltaRice => encode_rice(points),
        PointCodec::Unspecified => Err(CodecError::UnsupportedCodec(codec as i32)),
    }
}

/// Decodes a payload that claims `declared_count` points. Never panics and never allocates more
/// than the declared count (itself capped at [`MAX_POINTS`]) justifies.
pub fn decode(payload: &[u8], codec: i32, declared_count: usize) -> Result<Vec<RadarPoint>, CodecError> {
    check_count(declared_count)?;
    match PointCodec::try_from(codec) {
        Ok(PointCodec::RawF32) => decode_raw(payload, declared_count),
        Ok(PointCodec::QuantDeltaLz4) => decode_lz4(payload, declared_count),
        Ok(PointCodec::QuantDeltaRice) => decode_rice(payload, declared_count),
        _ => Err(CodecError::UnsupportedCodec(codec)),
    }
}

fn encode_raw(points: &[RadarPoint]) -> Result<Vec<u8>, CodecError> {
    let mut out = Vec::with_capacity(points.len() * RAW_POINT_BYTES);
    for (i, p) in points.iter().enumerate() {
        let values = fields(p);
        check_finite(i, &values)?;
        for v in values {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    Ok(out)
}

fn decode_raw(payload: &[u8], count: usize) -> Result<Vec<RadarPoint>, CodecError> {
    if payload.len() != count * RAW_POINT_BYTES {
        return Err(CodecError::LengthMismatch {
            expected: format!("{count} × {RAW_POINT_BYTES} bytes"),
            found: payload.len(),
        });
    }
    payload
        .chunks_exact(RAW_POINT_BYTES)
        .enumerate()
        .map(|(i, chunk)| {
            let mut v = [0f32; 6];
            for (k, b) in chunk.chunks_exact(4).enumerate() {
                v[k] = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
            }
            check_finite(i, &v)?;
            Ok(point_from(v))
        })
        .collect()
}

fn point_from(v: [f32; 6]) -> RadarPoint {
    RadarPoint { x_m: v[0], y_m: v[1], z_m: v[2], doppler_mps: v[3], snr_db: v[4], noise_db: v[5] }
}

/// Fixed-point representation of one point.
type Quantised = [i32; 6];

fn quantise(index: usize, p: &RadarPoint) -> Result<Quantised, CodecError> {
    let values = fields(p);
    check_finite(index, &values)?;
    let mut q = [0i32; 6];
    for k in 0..6 {
        let steps = (f64::from(values[k]) * PER_UNIT[k]).round();
        if steps.abs() > LIMIT[k] as f64 {
            return Err(CodecError::OutOfRange { index, field: FIELDS[k] });
        }
        q[k] = steps as i32;
    }
    Ok(q)
}

/// Spreads the low 21 bits of `v` so that two zero bits follow each bit.
fn spread3(v: u64) -> u64 {
    let mut x = v & 0x1f_ffff;
    x = (x | (x << 32)) & 0x1f00000000ffff;
    x = (x | (x << 16)) & 0x1f0000ff0000ff;
    x = (x | (x << 8)) & 0x100f00f00f00f00f;
    x = (x | (x << 4)) & 0x10c30c30c30c30c3;
    (x | (x << 2)) & 0x1249249249249249
}

/// Z-order key of a quantised position; positions beyond ±1048 m share the edge cell (order only).
fn morton_key(q: &Quantised) -> u64 {
    let axis = |v: i32| (i64::from(v) + (1 << 20)).clamp(0, (1 << 21) - 1) as u64;
    spread3(axis(q[0])) | (spread3(axis(q[1])) << 1) | (spread3(axis(q[2])) << 2)
}

fn zigzag(v: i64) -> u64 {
    ((v << 1) ^ (v >> 63)) as u64
}

fn unzigzag(v: u64) -> i64 {
    ((v >> 1) as i64) ^ -((v & 1) as i64)
}

fn put_varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// Reads one LEB128 varint of at most `max_bytes` bytes from `buf[*pos..]`.
fn get_varint(buf: &[u8], pos: &mut usize, max_bytes: usize, what: &'static str) -> Result<u64, CodecError> {
    let mut v = 0u64;
    for i in 0..max_bytes {
        let b = *buf.get(*pos).ok_or(CodecError::Truncated(what))?;
        *pos += 1;
        v |= u64::from(b & 0x7f) << (7 * i);
        if b & 0x80 == 0 {
            return Ok(v);
        }
    }
    Err(CodecError::Corrupt("varint too long"))
}

/// Quantises, orders along the Morton curve and returns the zig-zag deltas column by column
/// (x, y, z, doppler, snr, noise), `6 × n` values.
fn delta_columns(points: &[RadarPoint]) -> Result<Vec<u64>, CodecError> {
    let mut keyed: Vec<(u64, Quantised)> = points
        .iter()
        .enumerate()
        .map(|(i, p)| quantise(i, p).map(|q| (morton_key(&q), q)))
        .collect::<Result<_, _>>()?;
    keyed.sort_unstable();
    let mut deltas = Vec::with_capacity(points.len() * 6);
    for k in 0..6 {
        let mut prev = 0i64;
        for (_, q) in &keyed {
            let v = i64::from(q[k]);
            deltas.push(zigzag(v - prev));
            prev = v;
        }
    }
    Ok(deltas)
}

/// Inverse of [`delta_columns`] (in codec order), checking every value against the limits.
fn points_from_deltas(n: usize, deltas: &[u64]) -> Result<Vec<RadarPoint>, CodecError> {
    let mut q = vec![[0i32; 6]; n];
    for (k, column) in deltas.chunks_exact(n.max(1)).take(6).enumerate() {
        let mut prev = 0i64;
        for (point, &d) in q.iter_mut().zip(column) {
            let v = prev + unzigzag(d);
            if v.abs() > LIMIT[k] {
                return Err(CodecError::Corrupt("value outside the codec's range"));
            }
            point[k] = v as i32;
            prev = v;
        }
    }
    Ok(q.iter().map(|q| point_from(std::array::from_fn(|k| (f64::from(q[k]) * STEP[k]) as f32))).collect())
}

fn check_payload_count(payload: &[u8], pos: &mut usize, declared: usize) -> Result<(), CodecError> {
    let found = get_varint(payload, pos, 10, "point count")?;
    if found != declared as u64 {
        return Err(CodecError::CountMismatch { declared, found: usize::try_from(found).unwrap_or(usize::MAX) });
    }
    Ok(())
}

fn encode_lz4(points: &[RadarPoint]) -> Result<Vec<u8>, CodecError> {
    let deltas = delta_columns(points)?;
    let mut block = Vec::with_capacity(deltas.len() * 2);
    for d in deltas {
        put_varint(&mut block, d);
    }
    let compressed = lz4_flex::block::compress(&block);
    let mut out = Vec::with_capacity(compressed.len() + 6);
    put_varint(&mut out, points.len() as u64);
    put_varint(&mut out, block.len() as u64);
    out.extend_from_slice(&compressed);
    Ok(out)
}

fn decode_lz4(payload: &[u8], declared: usize) -> Result<Vec<RadarPoint>, CodecError> {
    let mut pos = 0;
    check_payload_count(payload, &mut pos, declared)?;
    let block_len = get_varint(payload, &mut pos, 10, "block length")?;
    let (min_block, max_block) = (declared * 6, declared * 6 * MAX_VARINT_BYTES);
    if block_len < min_block as u64 || block_len > max_block as u64 {
        return Err(CodecError::LengthMismatch {
            expected: format!("{min_block}..={max_block} bytes for {declared} points"),
            found: usize::try_from(block_len).unwrap_or(usize::MAX),
        });
    }
    let mut block = vec![0u8; block_len as usize];
    let written = lz4_flex::block::decompress_into(&payload[pos..], &mut block)
        .map_err(|_| CodecError::Corrupt("invalid LZ4 block"))?;
    if written != block.len() {
        return Err(CodecError::Corrupt("LZ4 block shorter than announced"));
    }
    let mut at = 0;
    let deltas = (0..declared * 6)
        .map(|_| get_varint(&block, &mut at, MAX_VARINT_BYTES, "point column"))
        .collect::<Result<Vec<_>, _>>()?;
    if at != block.len() {
        return Err(CodecError::Corrupt("trailing bytes after the last column"));
    }
    points_from_deltas(declared, &deltas)
}

/// Quotients at or above this are escaped: the escape run is followed by the raw value.
const RICE_ESCAPE: u64 = 24;
/// Raw width of an escaped value; zig-zag deltas stay below 2²³ by the limits.
const RICE_RAW_BITS: u32 = 24;

fn rice_cost(column: &[u64], k: u32) -> u64 {
    column
        .iter()
        .map(|&v| {
            let q = v >> k;
            if q < RICE_ESCAPE {
                q + 1 + u64::from(k)
            } else {
                RICE_ESCAPE + u64::from(RICE_RAW_BITS)
            }
        })
        .sum()
}

/// Near-optimal Rice parameter: around log2 of the column mean, the best of three.
fn rice_parameter(column: &[u64]) -> u32 {
    let mean = column.iter().sum::<u64>() / column.len().max(1) as u64;
    let k0 = 63 - mean.max(1).leading_zeros();
    (k0.saturating_sub(1)..=(k0 + 1).min(RICE_RAW_BITS - 1)).min_by_key(|&k| rice_cost(column, k)).unwrap_or(0)
}

/// LSB-first bit writer.
struct BitWriter {
    out: Vec<u8>,
    acc: u64,
    bits: u32,
}

impl BitWriter {
    /// Appends the low `width` (≤ 32) bits of `value`.
    fn put(&mut self, value: u64, width: u32) {
        self.acc |= value << self.bits;
        self.bits += width;
        if self.bits >= 32 {
            self.out.extend_from_slice(&(self.acc as u32).to_le_bytes());
            self.acc >>= 32;
            self.bits -= 32;
        }
    }
    fn finish(mut self) -> Vec<u8> {
        let tail = self.bits.div_ceil(8) as usize;
        self.out.extend_from_slice(&self.acc.to_le_bytes()[..tail]);
        self.out
    }
}

/// LSB-first bit reader over a byte slice; reading past the end is [`CodecError::Truncated`].
struct BitReader<'a> {
    buf: &'a [u8],
    pos: usize,
    acc: u64,
    bits: u32,
}

impl BitReader<'_> {
    /// Tops the window up to at least 57 bits, or to the end of the input.
    fn refill(&mut self) {
        while self.bits <= 56 {
            let Some(&b) = self.buf.get(self.pos) else {
                break;
            };
            self.acc |= u64::from(b) << self.bits;
            self.bits += 8;
            self.pos += 1;
        }
    }

    fn consume(&mut self, width: u32) {
        self.acc = if width >= 64 { 0 } else { self.acc >> width };
        self.bits -= width;
    }

    fn get(&mut self, width: u32) -> Result<u64, CodecError> {
        if self.bits < width {
            self.refill();
            if self.bits < width {
                return Err(CodecError::Truncated("Rice bit stream"));
            }
        }
        let v = self.acc & ((1u64 << width) - 1);
        self.consume(width);
        Ok(v)
    }

    /// A run of ones ended by a zero (the zero is consumed), or `max` ones (an escape).
    fn unary(&mut self, max: u32) -> Result<u64, CodecError> {
        if self.bits <= max {
            self.refill();
        }
        let ones = self.acc.trailing_ones().min(self.bits);
        if ones >= max {
            self.consume(max);
            return Ok(u64::from(max));
        }
        if ones == self.bits {
            return Err(CodecError::Truncated("Rice bit stream"));
        }
        self.consume(ones + 1);
        Ok(u64::from(ones))
    }

    /// Whether only zero padding (less than a byte) is left.
    fn at_clean_end(&self) -> bool {
        self.pos == self.buf.len() && self.bits < 8 && self.acc == 0
    }
}

fn encode_rice(points: &[RadarPoint]) -> Result<Vec<u8>, CodecError> {
    let n = points.len();
    let deltas = delta_columns(points)?;
    // about 7 bytes a point; one allocation in the common case
    let mut header = Vec::with_capacity(16 + n * 8);
    put_varint(&mut header, n as u64);
    if n == 0 {
        return Ok(header);
    }
    let mut w = BitWriter { out: header, acc: 0, bits: 0 };
    let params: Vec<u32> = deltas.chunks_exact(n).map(rice_parameter).collect();
    for &k in &params {
        w.put(u64::from(k), 8);
    }
    for (column, &k) in deltas.chunks_exact(n).zip(&params) {
        for &v in column {
            let q = v >> k;
            if q < RICE_ESCAPE {
                w.put((1u64 << q) - 1, q as u32 + 1); // q ones, then the terminating zero
                w.put(v & ((1u64 << k) - 1), k);
            } else {
                w.put((1u64 << RICE_ESCAPE) - 1, RICE_ESCAPE as u32);
                w.put(v, RICE_RAW_BITS);
            }
        }
    }
    Ok(w.finish())
}

fn decode_rice(payload: &[u8], declared: usize) -> Result<Vec<RadarPoint>, CodecError> {
    let mut pos = 0;
    check_payload_count(payload, &mut pos, declared)?;
    if declared == 0 {
        return if pos == payload.len() { Ok(Vec::new()) } else { Err(CodecError::Corrupt("trailing bytes")) };
    }
    let mut r = BitReader { buf: &payload[pos..], pos: 0, acc: 0, bits: 0 };
    let mut params = [0u32; 6];
    for k in params.iter_mut() {
        *k = r.get(8)? as u32;
        if *k >= RICE_RAW_BITS {
            return Err(CodecError::Corrupt("Rice parameter out of range"));
        }
    }
    let mut deltas = Vec::with_capacity(declared * 6);
    for &k in &params {
        for _ in 0..declared {
            let q = r.unary(RICE_ESCAPE as u32)?;
            deltas.push(if q < RICE_ESCAPE { (q << k) | r.get(k)? } else { r.get(RICE_RAW_BITS)? });
        }
    }
    if !r.at_clean_end() {
        return Err(CodecError::Corrupt("trailing bits after the last column"));
    }
    points_from_deltas(declared, &deltas)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pt(x: f32, y: f32, z: f32) -> RadarPoint {
        RadarPoint { x_m: x, y_m: y, z_m: z, doppler_mps: -0.27, snr_db: 12.3, noise_db: 48.1 }
    }

    #[test]
    fn zigzag_round_trips_extremes() {
        for v in [0i64, 1, -1, 2_000_000, -2_000_000, i32::MAX as i64, i32::MIN as i64] {
            assert_eq!(unzigzag(zigzag(v)), v);
        }
    }

    #[test]
    fn morton_orders_neighbours_together() {
        let a = morton_key(&[0, 0, 0, 0, 0, 0]);
        let b = morton_key(&[1, 0, 0, 0, 0, 0]);
        let far = morton_key(&[500_000, 0, 0, 0, 0, 0]);
        assert!(a < b && b < far);
    }

    #[test]
    fn quantised_round_trip_of_a_small_frame() {
        let pts = vec![pt(1.0, 2.0, 0.5), pt(-3.25, 0.001, 1.9994), pt(11.9, -6.0, 0.0)];
        let bytes = encode(&pts, PointCodec::QuantDeltaLz4).unwrap();
        let back = decode(&bytes, PointCodec::QuantDeltaLz4 as i32, 3).unwrap();
        assert_eq!(back.len(), 3);
        for p in &pts {
            assert!(back.iter().any(|b| (b.x_m - p.x_m).abs() <= 5e-4 && (b.z_m - p.z_m).abs() <= 5e-4));
        }
    }

    #[test]
    fn encoder_rejects_nan_and_out_of_range_naming_the_field() {
        let mut p = pt(1.0, 1.0, 1.0);
        p.snr_db = f32::NAN;
        assert_eq!(
            encode(&[pt(0.0, 0.0, 0.0), p], PointCodec::QuantDeltaLz4),
            Err(CodecError::NonFinite { index: 1, field: "snr_db" })
        );
        assert_eq!(
            encode(&[pt(2000.0, 0.0, 0.0)], PointCodec::QuantDeltaLz4),
            Err(CodecError::OutOfRange { index: 0, field: "x_m" })
        );
        assert_eq!(encode(&[p], PointCodec::RawF32), Err(CodecError::NonFinite { index: 0, field: "snr_db" }));
    }

    #[test]
    fn decoder_rejects_counts_beyond_the_cap_before_reading() {
        assert_eq!(
            decode(&[], PointCodec::QuantDeltaLz4 as i32, 1_000_000),
            Err(CodecError::TooManyPoints { count: 1_000_000, max: MAX_POINTS })
        );
    }

    #[test]
    fn decoder_rejects_mismatched_counts_and_unknown_codecs() {
        let bytes = encode(&[pt(1.0, 1.0, 1.0)], PointCodec::QuantDeltaLz4).unwrap();
        assert_eq!(
            decode(&bytes, PointCodec::QuantDeltaLz4 as i32, 2),
            Err(CodecError::CountMismatch { declared: 2, found: 1 })
        );
        assert_eq!(decode(&bytes, 99, 1), Err(CodecError::UnsupportedCodec(99)));
        assert!(matches!(decode(&bytes[..bytes.len() - 1], 2, 1), Err(CodecError::Corrupt(_))));
    }

    #[test]
    fn raw_decoder_rejects_nan_bytes() {
        let mut bytes = encode(&[pt(1.0, 1.0, 1.0)], PointCodec::RawF32).unwrap();
        bytes[8..12].copy_from_slice(&f32::INFINITY.to_le_bytes());
        assert_eq!(decode(&bytes, PointCodec::RawF32 as i32, 1), Err(CodecError::NonFinite { index: 0, field: "z_m" }));
    }
}
