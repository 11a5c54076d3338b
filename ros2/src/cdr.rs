//! Plain little-endian CDR (XCDR1, encapsulation `CDR_LE`), as ROS 2's DDS and rmw_zenoh put
//! messages on the wire and rosbag2 stores them.
//!
//! A payload is a 4-byte encapsulation header (`00 01 00 00`) and the message's fields in
//! order; a primitive of `n` bytes starts at a multiple of `n` (at most 8) counted from the end
//! of the header; strings are a `u32` length that counts a terminating NUL, the bytes and the
//! NUL; sequences are a `u32` count and their elements; nested messages add no padding of
//! their own.

/// The encapsulation header of a little-endian plain CDR payload.
pub const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Why bytes are not the CDR message they claim to be.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CdrError {
    /// The payload ends inside a field.
    #[error("the payload ends inside {0} (offset {1})")]
    Truncated(&'static str, usize),
    /// An encapsulation this reader does not speak.
    #[error("encapsulation {0:02x?} is not little-endian plain CDR (00 01)")]
    Encapsulation([u8; 2]),
    /// A string without its NUL or not UTF-8.
    #[error("a string at offset {0} is not NUL-terminated UTF-8")]
    BadString(usize),
    /// A sequence longer than the bytes that are left could hold.
    #[error("a sequence of {count} elements at offset {offset} is longer than the payload")]
    SequenceTooLong {
        /// Declared elements.
        count: u32,
        /// Where the count is.
        offset: usize,
    },
    /// Bytes left after the message.
    #[error("{0} bytes follow the message")]
    Trailing(usize),
}

/// Writes one CDR payload.
#[derive(Debug)]
pub struct CdrWriter {
    buf: Vec<u8>,
}

impl Default for CdrWriter {
    fn default() -> Self {
        Self::new()
    }
}

impl CdrWriter {
    /// A payload holding only the encapsulation header.
    pub fn new() -> Self {
        CdrWriter { buf: CDR_LE_HEADER.to_vec() }
    }

    fn align(&mut self, n: usize) {
        let at = self.buf.len() - CDR_LE_HEADER.len();
        self.buf.resize(self.buf.len() + (n - at % n) % n, 0);
    }

    /// The payload.
    pub fn finish(self) -> Vec<u8> {
        self.buf
    }

    /// A `uint8` / `byte`.
    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }

    /// An `int8`.
    pub fn i8(&mut self, v: i8) {
        self.buf.push(v as u8);
    }

    /// A `bool`.
    pub fn bool(&mut self, v: bool) {
        self.buf.push(u8::from(v));
    }

    /// A `uint32`.
    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    /// An `int32`.
    pub fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    /// A `float32`.
    pub fn f32(&mut self, v: f32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    /// A `float64`.
    pub fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    /// A `string`.
    pub fn string(&mut self, v: &str) {
        self.u32(v.len() as u32 + 1);
        self.buf.extend_from_slice(v.as_bytes());
        self.buf.push(0);
    }

    /// A sequence's element count (the elements follow).
    pub fn len(&mut self, n: usize) {
        self.u32(n as u32);
    }

    /// A `uint8[]` (count and bytes).
    pub fn bytes(&mut self, v: &[u8]) {
        self.len(v.len());
        self.buf.extend_from_slice(v);
    }
}

/// Reads one CDR payload; every read checks the bounds.
#[derive(Debug)]
pub struct CdrReader<'a> {
    buf: &'a [u8],
    at: usize,
}

impl<'a> CdrReader<'a> {
    /// Checks the encapsulation header.
    pub fn new(buf: &'a [u8]) -> Result<Self, CdrError> {
        if buf.len() < 4 {
            return Err(CdrError::Truncated("the encapsulation header", 0));
        }
        if buf[..2] != CDR_LE_HEADER[..2] {
            return Err(CdrError::Encapsulation([buf[0], buf[1]]));
        }
        Ok(CdrReader { buf, at: 4 })
    }

    /// Fails if bytes other than alignment padding follow the message.
    pub fn finish(self) -> Result<(), CdrError> {
        // a writer may pad the payload to a multiple of 4
        let left = self.buf.len() - self.at;
        if left >= 4 {
            return Err(CdrError::Trailing(left));
        }
        Ok(())
    }

    fn take(&mut self, n: usize, align: usize, what: &'static str) -> Result<&'a [u8], CdrError> {
        let rel = self.at - 4;
        let start = self.at + (align - rel % align) % align;
        let end = start.checked_add(n).filter(|e| *e <= self.buf.len()).ok_or(CdrError::Truncated(what, self.at))?;
        self.at = end;
        Ok(&self.buf[start..end])
    }

    fn array<const N: usize>(&mut self, align: usize, what: &'static str) -> Result<[u8; N], CdrError> {
        let b = self.take(N, align, what)?;
        let mut out = [0u8; N];
        out.copy_from_slice(b);
        Ok(out)
    }

    /// A `uint8`.
    pub fn u8(&mut self) -> Result<u8, CdrError> {
        Ok(self.take(1, 1, "a uint8")?[0])
    }

    /// An `int8`.
    pub fn i8(&mut self) -> Result<i8, CdrError> {
        Ok(self.take(1, 1, "an int8")?[0] as i8)
    }

    /// A `bool` (any non-zero byte is true).
    pub fn bool(&mut self) -> Result<bool, CdrError> {
        Ok(self.take(1, 1, "a bool")?[0] != 0)
    }

    /// A `uint32`.
    pub fn u32(&mut self) -> Result<u32, CdrError> {
        Ok(u32::from_le_bytes(self.array(4, "a uint32")?))
    }

    /// An `int32`.
    pub fn i32(&mut self) -> Result<i32, CdrError> {
        Ok(i32::from_le_bytes(self.array(4, "an int32")?))
    }

    /// A `float32`.
    pub fn f32(&mut self) -> Result<f32, CdrError> {
        Ok(f32::from_le_bytes(self.array(4, "a float32")?))
    }

    /// A `float64`.
    pub fn f64(&mut self) -> Result<f64, CdrError> {
        Ok(f64::from_le_bytes(self.array(8, "a float64")?))
    }

    /// A `string`.
    pub fn string(&mut self) -> Result<String, CdrError> {
        let offset = self.at;
        let n = self.u32()? as usize;
        let b = self.take(n, 1, "a string")?;
        match b.split_last() {
            Some((0, text)) => std::str::from_utf8(text).map(str::to_owned).map_err(|_| CdrError::BadString(offset)),
            // some writers encode the empty string as length 0
            None => Ok(String::new()),
            Some(_) => Err(CdrError::BadString(offset)),
        }
    }

    /// A sequence's element count, checked against the bytes left (each element takes at least
    /// `min_element_bytes`).
    pub fn len(&mut self, min_element_bytes: usize) -> Result<usize, CdrError> {
        let offset = self.at;
        let count = self.u32()?;
        if (count as usize).saturating_mul(min_element_bytes.max(1)) > self.buf.len() - self.at {
            return Err(CdrError::SequenceTooLong { count, offset });
        }
        Ok(count as usize)
    }

    /// A `uint8[]`.
    pub fn bytes(&mut self) -> Result<&'a [u8], CdrError> {
        let n = self.len(1)?;
        self.take(n, 1, "a byte sequence")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn alignment_counts_from_the_end_of_the_header() {
        let mut w = CdrWriter::new();
        w.u8(7);
        w.f64(1.5);
        w.string("ab");
        w.u8(1);
        w.u32(9);
        let b = w.finish();
        // header | 07 + 7 pad | f64 | len 3, "ab\0" | 01 (ends on a multiple of 4) | u32
        assert_eq!(b.len(), 4 + 8 + 8 + 4 + 3 + 1 + 4);
        assert_eq!(&b[4..5], &[7]);
        assert_eq!(&b[12..20], &1.5f64.to_le_bytes());
        assert_eq!(&b[20..27], &[3, 0, 0, 0, b'a', b'b', 0]);
        let mut r = CdrReader::new(&b).unwrap();
        assert_eq!(r.u8().unwrap(), 7);
        assert_eq!(r.f64().unwrap(), 1.5);
        assert_eq!(r.string().unwrap(), "ab");
        assert_eq!(r.u8().unwrap(), 1);
        assert_eq!(r.u32().unwrap(), 9);
        r.finish().unwrap();
    }

    #[test]
    fn hostile_payloads_are_errors_not_panics() {
        assert!(matches!(CdrReader::new(&[0, 1]), Err(CdrError::Truncated(..))));
        assert!(matches!(CdrReader::new(&[0, 0, 0, 0]), Err(CdrError::Encapsulation(_))));
        // a string whose length runs past the end, a sequence claiming 4 billion elements
        let mut r = CdrReader::new(&[0, 1, 0, 0, 200, 0, 0, 0, b'a']).unwrap();
        assert!(matches!(r.string(), Err(CdrError::Truncated(..))));
        let mut r = CdrReader::new(&[0, 1, 0, 0, 255, 255, 255, 255]).unwrap();
        assert!(matches!(r.len(1), Err(CdrError::SequenceTooLong { .. })));
        let mut r = CdrReader::new(&[0, 1, 0, 0, 2, 0, 0, 0, b'a', b'b']).unwrap();
        assert!(matches!(r.string(), Err(CdrError::BadString(4))));
        let r = CdrReader::new(&[0, 1, 0, 0, 1, 2, 3, 4, 5]).unwrap();
        assert!(matches!(r.finish(), Err(CdrError::Trailing(5))));
    }
}
