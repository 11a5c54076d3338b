//! Recordings: what a fusion server received and published, in one append-only file that a
//! killed process leaves readable up to its last complete record (format in
//! `docs/recording.md`).
//!
//! ```text
//! file   := MAGIC record*
//! record := body_len u32 LE | crc32(body) u32 LE | body
//! body   := direction u8 | time_ns i64 LE | key_len u16 LE | key (UTF-8) | payload
//! ```
//!
//! Each record reaches the operating system in one `write` call, so a `kill -9` can only cut
//! the last record short; the reader stops cleanly at such a torn tail and reports it, and a
//! recorder reopening the file cuts the tail off before appending. A CRC mismatch anywhere
//! else is corruption and is reported as such (with its offset), never silently skipped.

use std::fs::{File, OpenOptions};
use std::io::{self, BufReader, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, SyncSender, TrySendError};
use std::sync::Arc;

/// The first bytes of every recording (format version 1).
pub const MAGIC: &[u8; 8] = b"CPMLREC1";
/// Largest body a reader accepts (a bigger length is corruption, not a record).
pub const MAX_BODY_BYTES: u32 = 16 << 20;
const HEAD_BYTES: usize = 8;
const BODY_FIXED_BYTES: usize = 1 + 8 + 2;

/// Which way a message went at the recorder.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Direction {
    /// A sample the server received (radar frame, pose).
    Received = 1,
    /// A sample the server published (occupancy frame, graph summary).
    Published = 2,
}

/// One recorded message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Record {
    /// Received or published.
    pub direction: Direction,
    /// When, ns (the recorder's clock: Unix time at the server).
    pub time_ns: i64,
    /// The Zenoh key expression.
    pub key: String,
    /// The message bytes as they crossed Zenoh (protobuf).
    pub payload: Vec<u8>,
}

/// What went wrong with a recording.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// The file could not be opened, read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: io::Error,
    },
    /// Not a recording (wrong magic).
    #[error("{path} is not a CPML recording (it does not start with {magic:?})", magic = String::from_utf8_lossy(MAGIC))]
    NotARecording {
        /// The file.
        path: PathBuf,
    },
    /// A complete record whose checksum or fields are wrong.
    #[error("{path}: record at byte {offset} is corrupt: {why}")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// Where the record starts.
        offset: u64,
        /// What is wrong.
        why: String,
    },
    /// A record that cannot be written (a key longer than 65535 bytes, a body over the limit).
    #[error("record too large to write: {0}")]
    TooLarge(String),
}

/// A record's bytes on disk (head + body), from borrowed parts: one copy of the payload.
pub fn encode_record(direction: Direction, time_ns: i64, key: &str, payload: &[u8]) -> Result<Vec<u8>, RecordingError> {
    let key = key.as_bytes();
    let key_len = u16::try_from(key.len()).map_err(|_| RecordingError::TooLarge("key over 65535 bytes".into()))?;
    let body_len = BODY_FIXED_BYTES + key.len() + payload.len();
    if body_len > MAX_BODY_BYTES as usize {
        return Err(RecordingError::TooLarge(format!("{body_len} bytes > {MAX_BODY_BYTES}")));
    }
    let mut out = Vec::with_capacity(HEAD_BYTES + body_len);
    out.extend_from_slice(&(body_len as u32).to_le_bytes());
    out.extend_from_slice(&[0; 4]); // the checksum, once the body is in place
    out.push(direction as u8);
    out.extend_from_slice(&time_ns.to_le_bytes());
    out.extend_from_slice(&key_len.to_le_bytes());
    out.extend_from_slice(key);
    out.extend_from_slice(payload);
    let crc = crc32fast::hash(&out[HEAD_BYTES..]);
    out[4..8].copy_from_slice(&crc.to_le_bytes());
    Ok(out)
}

impl Record {
    /// The record's bytes on disk (head + body).
    pub fn encode(&self) -> Result<Vec<u8>, RecordingError> {
        encode_record(self.direction, self.time_ns, &self.key, &self.payload)
    }

    fn decode(body: &[u8]) -> Result<Record, String> {
        if body.len() < BODY_FIXED_BYTES {
            return Err(format!("body of {} bytes is shorter than its fixed fields", body.len()));
        }
        let direction = match body[0] {
            1 => Direction::Received,
            2 => Direction::Published,
            d => return Err(format!("unknown direction {d}")),
        };
        let time_ns = i64::from_le_bytes(body[1..9].try_into().map_err(|_| "time")?);
        let key_len = u16::from_le_bytes([body[9], body[10]]) as usize;
        let rest = &body[BODY_FIXED_BYTES..];
        if key_len > rest.len() {
            return Err(format!("key of {key_len} bytes runs past the body"));
        }
        let key = std::str::from_utf8(&rest[..key_len]).map_err(|_| "the key is not UTF-8".to_owned())?.to_owned();
        Ok(Record { direction, time_ns, key, payload: rest[key_len..].to_vec() })
    }
}

/// Why reading stopped before the end of the file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TornTail {
    /// Where the incomplete record starts (the file's valid length).
    pub offset: u64,
    /// Bytes after it.
    pub bytes: u64,
}

/// Reads a recording record by record.
pub struct RecordingReader {
    path: PathBuf,
    input: BufReader<File>,
    offset: u64,
    len: u64,
    torn: Option<TornTail>,
    failed: bool,
}

fn io_err(path: &Path) -> impl Fn(io::Error) -> RecordingError + '_ {
    move |source| RecordingError::Io { path: path.to_owned(), source }
}

impl RecordingReader {
    /// Opens a recording and checks its magic.
    pub fn open(path: &Path) -> Result<Self, RecordingError> {
        let file = File::open(path).map_err(io_err(path))?;
        let len = file.metadata().map_err(io_err(path))?.len();
        let mut input = BufReader::new(file);
        let mut magic = [0u8; 8];
        if input.read_exact(&mut magic).is_err() || &magic != MAGIC {
            return Err(RecordingError::NotARecording { path: path.to_owned() });
        }
        Ok(RecordingReader { path: path.to_owned(), input, offset: MAGIC.len() as u64, len, torn: None, failed: false })
    }

    /// After the last record: the incomplete record the file ends with, if any (what a killed
    /// writer leaves).
    pub fn torn_tail(&self) -> Option<TornTail> {
        self.torn
    }

    /// The length of the complete records read so far (magic included).
    pub fn valid_len(&self) -> u64 {
        self.offset
    }

    fn next_record(&mut self) -> Option<Result<Record, RecordingError>> {
        let start = self.offset;
        let remaining = self.len - start;
        if remaining == 0 {
            return None;
        }
        let torn = |s: &mut Self| {
            s.torn = Some(TornTail { offset: start, bytes: remaining });
            None
        };
        if remaining < HEAD_BYTES as u64 {
            return torn(self);
        }
        let mut head = [0u8; HEAD_BYTES];
        if let Err(e) = self.input.read_exact(&mut head) {
            return Some(Err(io_err(&self.path)(e)));
        }
        let body_len = u32::from_le_bytes([head[0], head[1], head[2], head[3]]);
        let crc = u32::from_le_bytes([head[4], head[5], head[6], head[7]]);
        let corrupt =
            |s: &Self, why: String| Some(Err(RecordingError::Corrupt { path: s.path.clone(), offset: start, why }));
        if body_len > MAX_BODY_BYTES || (body_len as usize) < BODY_FIXED_BYTES {
            return corrupt(self, format!("length {body_len} is outside {BODY_FIXED_BYTES}..={MAX_BODY_BYTES}"));
        }
        if remaining < (HEAD_BYTES as u64 + u64::from(body_len)) {
            return torn(self);
        }
        let mut body = vec![0u8; body_len as usize];
        if let Err(e) = self.input.read_exact(&mut body) {
            return Some(Err(io_err(&self.path)(e)));
        }
        if crc32fast::hash(&body) != crc {
            // the last record of the file may be one whose bytes did not all reach the disk
            if start + HEAD_BYTES as u64 + u64::from(body_len) == self.len {
                return torn(self);
            }
            return corrupt(self, "checksum mismatch".into());
        }
        match Record::decode(&body) {
            Ok(record) => {
                self.offset = start + HEAD_BYTES as u64 + u64::from(body_len);
                Some(Ok(record))
            }
            Err(why) => corrupt(self, why),
        }
    }
}

impl Iterator for RecordingReader {
    type Item = Result<Record, RecordingError>;

    /// The next complete record; `None` at the end or at a torn tail (see
    /// [`RecordingReader::torn_tail`]). After an error, `None`.
    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        let next = self.next_record();
        self.failed = matches!(next, Some(Err(_)));
        next
    }
}

/// Appends records to a recording, one `write` per record.
pub struct Recorder {
    path: PathBuf,
    file: File,
}

impl Recorder {
    /// Creates `path`, or reopens an existing recording: its torn tail (if a writer was killed)
    /// is cut off and new records follow the last complete one. A file that is not a recording
    /// is refused, so nothing else gets overwritten.
    pub fn open(path: &Path) -> Result<Self, RecordingError> {
        let exists = path.metadata().is_ok_and(|m| m.len() > 0);
        let valid_len = if exists {
            let mut reader = RecordingReader::open(path)?;
            for r in reader.by_ref() {
                r?;
            }
            Some(reader.valid_len())
        } else {
            None
        };
        let mut file =
            OpenOptions::new().create(true).read(true).write(true).truncate(false).open(path).map_err(io_err(path))?;
        match valid_len {
            Some(len) => {
                file.set_len(len).map_err(io_err(path))?;
                file.seek(SeekFrom::End(0)).map_err(io_err(path))?;
            }
            None => {
                file.set_len(0).map_err(io_err(path))?;
                file.write_all(MAGIC).map_err(io_err(path))?;
            }
        }
        Ok(Recorder { path: path.to_owned(), file })
    }

    /// Appends encoded record bytes (from [`Record::encode`]) in one write.
    pub fn append_encoded(&mut self, bytes: &[u8]) -> Result<(), RecordingError> {
        self.file.write_all(bytes).map_err(io_err(&self.path))
    }

    /// Appends one record.
    pub fn append(&mut self, record: &Record) -> Result<(), RecordingError> {
        self.append_encoded(&record.encode()?)
    }

    /// Forces the records to the disk (a killed process needs no sync; a power cut does).
    pub fn sync(&self) -> Result<(), RecordingError> {
        self.file.sync_data().map_err(io_err(&self.path))
    }
}

/// Records queued between the live system and the writer thread.
pub const QUEUE_RECORDS: usize = 8192;

/// What the writer thread did.
#[derive(Debug, Default)]
pub struct RecordingCounts {
    /// Records written.
    pub written: AtomicU64,
    /// Records dropped: the queue was full or the record could not be encoded.
    pub dropped: AtomicU64,
    /// Write failures (logged by the caller via [`RecordingSink::last_error`]).
    pub failed: AtomicU64,
}

/// A handle that hands records to a writer thread without blocking: the live path never
/// waits for the disk; a full queue drops the record and counts it.
#[derive(Clone)]
pub struct RecordingSink {
    /// `None` tells the thread to stop (clones held elsewhere, e.g. by callbacks a library has
    /// not dropped yet, must not keep it alive).
    tx: SyncSender<Option<Vec<u8>>>,
    counts: Arc<RecordingCounts>,
    last_error: Arc<std::sync::Mutex<Option<String>>>,
}

impl RecordingSink {
    /// Starts the writer thread on `recorder`; it ends at [`RecordingSink::stop`] or when every
    /// sink is dropped, after writing what was queued.
    pub fn spawn(mut recorder: Recorder) -> Result<(Self, std::thread::JoinHandle<()>), RecordingError> {
        let (tx, rx) = sync_channel::<Option<Vec<u8>>>(QUEUE_RECORDS);
        let counts = Arc::new(RecordingCounts::default());
        let last_error = Arc::new(std::sync::Mutex::new(None));
        let (c, e) = (counts.clone(), last_error.clone());
        let path = recorder.path.clone();
        let thread = std::thread::Builder::new()
            .name("cpml-recorder".into())
            .spawn(move || {
                for bytes in rx.iter().map_while(|b| b) {
                    match recorder.append_encoded(&bytes) {
                        Ok(()) => c.written.fetch_add(1, Ordering::Relaxed),
                        Err(err) => {
                            *e.lock().unwrap_or_else(|p| p.into_inner()) = Some(err.to_string());
                            c.failed.fetch_add(1, Ordering::Relaxed)
                        }
                    };
                }
                let _ = recorder.sync();
            })
            .map_err(|source| RecordingError::Io { path, source })?;
        Ok((RecordingSink { tx, counts, last_error }, thread))
    }

    /// Queues one record (never blocks).
    pub fn record(&self, direction: Direction, time_ns: i64, key: &str, payload: &[u8]) {
        let queued = encode_record(direction, time_ns, key, payload).map(|bytes| self.tx.try_send(Some(bytes)));
        if !matches!(queued, Ok(Ok(()))) {
            self.counts.dropped.fetch_add(1, Ordering::Relaxed);
            if let Ok(Err(TrySendError::Disconnected(_))) = queued {
                self.counts.failed.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Asks the writer thread to finish: what was queued before is written and synced, later
    /// records are dropped (counted). Waits for room in the queue.
    pub fn stop(&self) {
        let _ = self.tx.send(None);
    }

    /// The counters.
    pub fn counts(&self) -> &RecordingCounts {
        &self.counts
    }

    /// The last write error, if any.
    pub fn last_error(&self) -> Option<String> {
        self.last_error.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("cpml-rec-{}-{name}", std::process::id()))
    }

    fn sample(i: i64) -> Record {
        Record {
            direction: if i % 2 == 0 { Direction::Received } else { Direction::Published },
            time_ns: 1_000 + i,
            key: format!("cpml/robot/{}/radar", i % 3),
            payload: (0..(i % 30) as u8 * 7).collect(),
        }
    }

    fn read_all(path: &Path) -> (Vec<Record>, Option<TornTail>) {
        let mut r = RecordingReader::open(path).unwrap();
        let records = r.by_ref().collect::<Result<Vec<_>, _>>().unwrap();
        (records, r.torn_tail())
    }

    #[test]
    fn records_round_trip_and_a_reopened_file_appends() {
        let path = temp("round-trip");
        let _ = std::fs::remove_file(&path);
        let mut rec = Recorder::open(&path).unwrap();
        for i in 0..5 {
            rec.append(&sample(i)).unwrap();
        }
        drop(rec);
        let mut rec = Recorder::open(&path).unwrap();
        rec.append(&sample(5)).unwrap();
        drop(rec);
        let (records, torn) = read_all(&path);
        assert_eq!(records, (0..6).map(sample).collect::<Vec<_>>());
        assert_eq!(torn, None);
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn every_truncation_reads_back_the_complete_records_and_reopening_cuts_the_tail() {
        let path = temp("truncate");
        let _ = std::fs::remove_file(&path);
        let mut rec = Recorder::open(&path).unwrap();
        let mut ends = vec![MAGIC.len() as u64];
        for i in 0..4 {
            let bytes = sample(i).encode().unwrap();
            rec.append_encoded(&bytes).unwrap();
            ends.push(ends.last().unwrap() + bytes.len() as u64);
        }
        drop(rec);
        let full = std::fs::read(&path).unwrap();
        for cut in MAGIC.len()..full.len() {
            std::fs::write(&path, &full[..cut]).unwrap();
            let complete = ends.iter().filter(|e| **e <= cut as u64).count() - 1;
            let (records, torn) = read_all(&path);
            assert_eq!(records.len(), complete, "cut at {cut}");
            let torn_expected = !ends.contains(&(cut as u64));
            assert_eq!(torn.is_some(), torn_expected, "cut at {cut}");
        }
        // a writer reopening a torn file continues after the last complete record
        std::fs::write(&path, &full[..full.len() - 3]).unwrap();
        let mut rec = Recorder::open(&path).unwrap();
        rec.append(&sample(9)).unwrap();
        drop(rec);
        let (records, torn) = read_all(&path);
        assert_eq!(records, vec![sample(0), sample(1), sample(2), sample(9)]);
        assert_eq!(torn, None);
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn corruption_and_foreign_files_are_errors() {
        let path = temp("corrupt");
        let _ = std::fs::remove_file(&path);
        let mut rec = Recorder::open(&path).unwrap();
        for i in 0..3 {
            rec.append(&sample(i)).unwrap();
        }
        drop(rec);
        let mut bytes = std::fs::read(&path).unwrap();
        bytes[MAGIC.len() + 8 + 3] ^= 0xff; // inside the first record's body
        std::fs::write(&path, &bytes).unwrap();
        let mut r = RecordingReader::open(&path).unwrap();
        let e = r.next().unwrap().unwrap_err().to_string();
        assert!(e.contains("byte 8") && e.contains("checksum"), "{e}");
        assert!(r.next().is_none());
        // a recorder refuses to append to it rather than bury the damage
        assert!(Recorder::open(&path).is_err());
        std::fs::write(&path, b"hello world, not a recording").unwrap();
        assert!(matches!(RecordingReader::open(&path), Err(RecordingError::NotARecording { .. })));
        assert!(matches!(Recorder::open(&path), Err(RecordingError::NotARecording { .. })));
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn the_sink_writes_from_its_thread_and_counts() {
        let path = temp("sink");
        let _ = std::fs::remove_file(&path);
        let (sink, thread) = RecordingSink::spawn(Recorder::open(&path).unwrap()).unwrap();
        for i in 0..100 {
            let r = sample(i);
            sink.record(r.direction, r.time_ns, &r.key, &r.payload);
        }
        let counts = sink.counts.clone();
        let straggler = sink.clone();
        sink.stop();
        thread.join().unwrap(); // ends although a clone is alive
        straggler.record(Direction::Received, 0, "k", b"late");
        assert_eq!(counts.written.load(Ordering::Relaxed), 100);
        assert_eq!(counts.dropped.load(Ordering::Relaxed), 1);
        assert_eq!(read_all(&path).0.len(), 100);
        std::fs::remove_file(&path).unwrap();
    }
}
