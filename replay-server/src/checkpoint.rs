//! Incremental checkpoints of a [`Table`], written while inserts and samples go on, and
//! restore from the newest complete one.
//!
//! Each checkpoint file `ckpt-<seq>.ckpt` holds the steps added since the previous
//! checkpoint (their immutable metadata and payload bytes) and the table's whole mutable
//! state as of its cut: per live step its flags (truncations come later), item status,
//! times sampled and priority; the open episodes; the rate-limiter counters; the selector's
//! random state and the event counters; (from format 2) each stream's last closed episode,
//! by which a step sent again is known after a restore, and the count of such repeats.
//! Format 1 files (without those) are still restored. A restore of checkpoint k reads its state and the
//! steps of the live window [cut − capacity, cut) from k and the files before it, which
//! must chain without gaps.
//!
//! Writing takes the table lock only to copy the (small) metadata and state; the payload
//! bytes are streamed from the ring without the lock, under a pin that moves forward as
//! records are written, so an insert waits only if it laps the writer. Files are written
//! as `.tmp`, fsynced and renamed; a trailer carries a CRC-32 of every byte before it and
//! the file length. A torn file (truncated, bytes flipped) fails the check and is skipped,
//! and so is every checkpoint whose chain needs it.

use std::fs::{self, File};
use std::io::{BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use mmrl_shared::validate::OpenStream;
use mmrl_shared::wire::EnvSpec;

use crate::config::ReplayConfig;
use crate::limiter::LimiterCounters;
use crate::table::{
    Counters, Durable, ItemState, NONE, OpenEpisode, Pin, StepMeta, Table, TableError,
};

const MAGIC: &[u8; 8] = b"MMRLRPC1";
const END_MAGIC: &[u8; 8] = b"MMRLEND1";
/// 2: the streams' last closed episodes and the repeat count follow the state section.
const FORMAT_VERSION: u32 = 2;
/// The oldest format a restore reads.
const OLDEST_FORMAT_VERSION: u32 = 1;
const HEADER_LEN: u64 = 8 + 4 + 4 + 8 * 8;
const TRAILER_LEN: u64 = 4 + 4 + 8 + 8;
const STATE_ENTRY_LEN: u64 = 16;

/// Why a checkpoint could not be written or restored.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// A file operation on a checkpoint file or its folder failed.
    #[error("checkpoint i/o on {path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The checkpoint was written for a table of other settings than the current one.
    #[error(
        "checkpoint {path} was written for another table ({what}: checkpoint {found}, now \
         {expected}); move the folder away or restore with the old settings"
    )]
    Incompatible {
        /// The checkpoint file.
        path: PathBuf,
        /// The setting that differs (layout hash, capacity, ring slots, payload bytes).
        what: &'static str,
        /// The checkpoint's value.
        found: u64,
        /// The current table's value.
        expected: u64,
    },
    /// A restored step could not be written: the table being restored into has readers.
    #[error("restoring {path}: step {id} would overwrite a record a reader holds")]
    RestoreIntoLiveTable {
        /// The checkpoint file.
        path: PathBuf,
        /// The step.
        id: u64,
    },
    /// The table to restore into could not be built.
    #[error("building the restored table: {0}")]
    Table(#[from] TableError),
}

pub(crate) fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// What one written checkpoint holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CheckpointInfo {
    /// Sequence number (file name).
    pub seq: u64,
    /// Steps `[from, cut)` were written by this file.
    pub from: u64,
    /// The table's `next_id` at the snapshot.
    pub cut: u64,
    /// File size in bytes.
    pub bytes: u64,
}

/// Writes incremental checkpoints of one table into a folder.
#[derive(Debug)]
pub struct Checkpointer {
    dir: PathBuf,
    next_seq: u64,
    last_cut: u64,
    /// Oldest live step of the last two checkpoints (files wholly below are deleted).
    keep_from: [u64; 2],
    /// Cuts of the last two checkpoints written or restored, older first.
    cuts: [u64; 2],
}

fn file_name(seq: u64) -> String {
    format!("ckpt-{seq:010}.ckpt")
}

/// Checkpoint files of a folder, by sequence number ascending.
fn list(dir: &Path) -> Result<Vec<(u64, PathBuf)>, CheckpointError> {
    numbered_files(dir, "ckpt-", ".ckpt")
}

/// The files of `dir` named `<prefix><number><suffix>`, with their numbers, ascending (none
/// when the folder does not exist): the replay's checkpoint and journal files.
pub(crate) fn numbered_files(
    dir: &Path,
    prefix: &str,
    suffix: &str,
) -> Result<Vec<(u64, PathBuf)>, CheckpointError> {
    let mut files = Vec::new();
    let entries = match fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(err) if err.kind() == std::io::ErrorKind::NotFound => return Ok(files),
        Err(err) => return Err(io(dir)(err)),
    };
    for entry in entries {
        let entry = entry.map_err(io(dir))?;
        let name = entry.file_name();
        if let Some(number) = name
            .to_string_lossy()
            .strip_prefix(prefix)
            .and_then(|rest| rest.strip_suffix(suffix))
            .and_then(|digits| digits.parse::<u64>().ok())
        {
            files.push((number, entry.path()));
        }
    }
    files.sort();
    Ok(files)
}

/// A little-endian writer that keeps a CRC of what it wrote.
pub(crate) struct CrcWriter<W: Write> {
    pub(crate) inner: W,
    pub(crate) crc: crc32fast::Hasher,
    pub(crate) written: u64,
}

impl<W: Write> CrcWriter<W> {
    /// A writer over `inner` with an empty CRC.
    pub(crate) fn new(inner: W) -> Self {
        CrcWriter {
            inner,
            crc: crc32fast::Hasher::new(),
            written: 0,
        }
    }
    pub(crate) fn bytes(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        self.crc.update(bytes);
        self.written += bytes.len() as u64;
        self.inner.write_all(bytes)
    }
    pub(crate) fn u32(&mut self, v: u32) -> std::io::Result<()> {
        self.bytes(&v.to_le_bytes())
    }
    pub(crate) fn u64(&mut self, v: u64) -> std::io::Result<()> {
        self.bytes(&v.to_le_bytes())
    }
    pub(crate) fn f32(&mut self, v: f32) -> std::io::Result<()> {
        self.bytes(&v.to_le_bytes())
    }
    pub(crate) fn f64(&mut self, v: f64) -> std::io::Result<()> {
        self.bytes(&v.to_le_bytes())
    }
}

/// Bytes of one step record on disk before its payload ([`write_step_record`]).
pub(crate) const RECORD_META_LEN: u64 = 8 * 3 + 4 * 6;

/// One stored step on disk, in checkpoints and in the journal: its immutable metadata
/// (`RECORD_META_LEN` bytes), then its payload bytes.
pub(crate) fn write_step_record<W: Write>(
    w: &mut CrcWriter<W>,
    meta: &StepMeta,
    payload: &[u8],
) -> std::io::Result<()> {
    w.u64(meta.prev)?;
    w.u64(meta.episode)?;
    w.u64(meta.policy_version)?;
    w.u32(meta.actor)?;
    w.u32(meta.env_slot)?;
    w.u32(meta.step_index)?;
    w.u32(u32::from(meta.flags))?;
    w.f32(meta.reward)?;
    w.f32(meta.discount)?;
    w.bytes(payload)
}

/// Reads the metadata [`write_step_record`] wrote for step `id` (its payload follows).
pub(crate) fn read_step_meta<R: Read>(r: &mut Reader<R>, id: u64) -> std::io::Result<StepMeta> {
    let prev = r.u64()?;
    let episode = r.u64()?;
    let policy_version = r.u64()?;
    let actor = r.u32()?;
    let env_slot = r.u32()?;
    let step_index = r.u32()?;
    let flags = r.u32()? as u8;
    let reward = r.f32()?;
    let discount = r.f32()?;
    Ok(StepMeta {
        id,
        prev,
        next: NONE,
        episode,
        policy_version,
        actor,
        env_slot,
        step_index,
        times_sampled: 0,
        reward,
        discount,
        flags,
        item: false,
    })
}

/// What one checkpoint writes: the records `from..cut` and the table's mutable state.
struct Snapshot {
    cut: u64,
    oldest: u64,
    from: u64,
    records: Vec<StepMeta>,
    durable: Durable,
}

impl Checkpointer {
    /// A checkpointer for `dir` (created if missing) that goes on after the files there.
    /// Files newer than `restored_seq` (when given: the checkpoint the table was restored
    /// from) are removed, since the restored table will reuse their step ids.
    pub fn new(dir: &Path, restored: Option<&RestoreInfo>) -> Result<Self, CheckpointError> {
        fs::create_dir_all(dir).map_err(io(dir))?;
        let files = list(dir)?;
        let mut next_seq = files.last().map_or(1, |(seq, _)| seq + 1);
        let mut last_cut = 0;
        let mut keep_from = [0, 0];
        let mut cuts = [0, 0];
        match restored {
            Some(info) => {
                for (seq, path) in &files {
                    if *seq > info.seq {
                        fs::remove_file(path).map_err(io(path))?;
                    }
                }
                next_seq = info.seq + 1;
                last_cut = info.cut;
                keep_from = [info.oldest, info.oldest];
                cuts = [info.cut, info.cut];
            }
            None => {
                // A fresh table: older files would describe other step ids.
                for (_, path) in &files {
                    fs::remove_file(path).map_err(io(path))?;
                }
            }
        }
        Ok(Checkpointer {
            dir: dir.to_path_buf(),
            next_seq,
            last_cut,
            keep_from,
            cuts,
        })
    }

    /// Cuts of the last two checkpoints written (or restored), older first: a restore
    /// starts from one of them, so the journal needs no step below the older one.
    pub fn cuts(&self) -> [u64; 2] {
        self.cuts
    }

    /// The folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    fn snapshot<'t>(&self, table: &'t Table) -> (Snapshot, Pin<'t>) {
        let store = table.store();
        let cut = store.end();
        let oldest = store.oldest();
        let from = self.last_cut.clamp(oldest, cut);
        let snapshot = Snapshot {
            cut,
            oldest,
            from,
            records: store.metas(from..cut),
            durable: store.durable(),
        };
        (snapshot, store.pin(from))
    }

    /// Writes one incremental checkpoint while the table keeps serving.
    pub fn write(&mut self, table: &Table) -> Result<CheckpointInfo, CheckpointError> {
        let (snapshot, mut pin) = self.snapshot(table);
        let result = self.write_file(table, &snapshot, &mut pin);
        drop(pin);
        if result.is_err() {
            // A failed write (a full disk, say) leaves no partial file taking the space;
            // the next checkpoint starts from the same cut, and older files are untouched.
            let _ = fs::remove_file(self.dir.join(format!("ckpt-{:010}.tmp", self.next_seq)));
        }
        let info = result?;
        self.last_cut = snapshot.cut;
        self.keep_from = [self.keep_from[1], snapshot.oldest];
        self.cuts = [self.cuts[1], snapshot.cut];
        self.next_seq += 1;
        self.collect_garbage()?;
        Ok(info)
    }

    fn write_file(
        &self,
        table: &Table,
        snap: &Snapshot,
        pin: &mut Pin<'_>,
    ) -> Result<CheckpointInfo, CheckpointError> {
        let seq = self.next_seq;
        let final_path = self.dir.join(file_name(seq));
        let tmp_path = self.dir.join(format!("ckpt-{seq:010}.tmp"));
        let file = File::create(&tmp_path).map_err(io(&tmp_path))?;
        let mut w = CrcWriter::new(BufWriter::with_capacity(1 << 20, file));
        let payload_len = table.layout.total;
        let e = io(&tmp_path);
        (|| -> std::io::Result<()> {
            w.bytes(MAGIC)?;
            w.u32(FORMAT_VERSION)?;
            w.u32(0)?;
            w.u64(seq)?;
            w.u64(table.spec.layout_hash)?;
            w.u64(table.geometry.capacity)?;
            w.u64(table.geometry.slots)?;
            w.u64(payload_len as u64)?;
            w.u64(snap.from)?;
            w.u64(snap.cut)?;
            w.u64(snap.oldest)?;
            for (index, meta) in snap.records.iter().enumerate() {
                let id = snap.from + index as u64;
                // The pin covers every id from here to the cut.
                write_step_record(&mut w, meta, &pin.record(id)[..payload_len])?;
                if index % 256 == 255 {
                    pin.advance(id + 1);
                }
            }
            let durable = &snap.durable;
            for live in &durable.live {
                w.bytes(&[live.flags, u8::from(live.item), 0, 0])?;
                w.u32(live.times_sampled)?;
                w.f64(live.priority)?;
            }
            w.u64(durable.episodes.len() as u64)?;
            for ((actor, slot), open) in &durable.episodes {
                w.u32(*actor)?;
                w.u32(*slot)?;
                w.u64(open.episode)?;
                w.u64(open.last_id)?;
                w.u32(open.last_index)?;
                w.u32(0)?;
            }
            let l = &durable.limiter;
            for v in [l.inserts, l.samples, l.deletes, durable.rng] {
                w.u64(v)?;
            }
            let c = &durable.counters;
            for v in [
                c.steps_inserted,
                c.items_sampled,
                c.batches,
                c.insert_waits,
                c.sample_waits,
                c.insert_timeouts,
                c.sample_timeouts,
                c.episodes_truncated,
            ] {
                w.u64(v)?;
            }
            for v in c.rejected.by_reason {
                w.u64(v)?;
            }
            w.f64(durable.max_priority)?;
            w.u64(durable.closed.len() as u64)?;
            for ((actor, slot), closed) in &durable.closed {
                w.u32(*actor)?;
                w.u32(*slot)?;
                w.u64(closed.episode)?;
                w.u32(closed.last_index)?;
                w.u32(0)?;
            }
            w.u64(c.repeats)?;
            let crc = w.crc.clone().finalize();
            let total = w.written + TRAILER_LEN;
            w.inner.write_all(&crc.to_le_bytes())?;
            w.inner.write_all(&0u32.to_le_bytes())?;
            w.inner.write_all(&total.to_le_bytes())?;
            w.inner.write_all(END_MAGIC)?;
            let file = w.inner.into_inner().map_err(|err| err.into_error())?;
            file.sync_all()
        })()
        .map_err(e)?;
        fs::rename(&tmp_path, &final_path).map_err(io(&final_path))?;
        if let Ok(dir) = File::open(&self.dir) {
            let _ = dir.sync_all();
        }
        let bytes = fs::metadata(&final_path).map_err(io(&final_path))?.len();
        Ok(CheckpointInfo {
            seq,
            from: snap.from,
            cut: snap.cut,
            bytes,
        })
    }

    /// Deletes files no longer needed by the last two checkpoints, and stray `.tmp` files.
    fn collect_garbage(&self) -> Result<(), CheckpointError> {
        let keep = self.keep_from[0].min(self.keep_from[1]);
        for (seq, path) in list(&self.dir)? {
            if seq + 2 >= self.next_seq {
                continue;
            }
            if let Ok(header) = read_header(&path)
                && header.cut <= keep
            {
                fs::remove_file(&path).map_err(io(&path))?;
            }
        }
        if let Ok(entries) = fs::read_dir(&self.dir) {
            for entry in entries.flatten() {
                let path = entry.path();
                if path.extension().is_some_and(|ext| ext == "tmp") {
                    let _ = fs::remove_file(path);
                }
            }
        }
        Ok(())
    }
}

/// The fixed header of a checkpoint file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct FileHeader {
    version: u32,
    seq: u64,
    layout_hash: u64,
    capacity: u64,
    slots: u64,
    payload_len: u64,
    from: u64,
    cut: u64,
    oldest: u64,
}

fn read_u64(bytes: &[u8], at: usize) -> u64 {
    let mut b = [0u8; 8];
    b.copy_from_slice(&bytes[at..at + 8]);
    u64::from_le_bytes(b)
}

fn read_header(path: &Path) -> Result<FileHeader, String> {
    let mut file = File::open(path).map_err(|e| e.to_string())?;
    let mut bytes = [0u8; HEADER_LEN as usize];
    file.read_exact(&mut bytes)
        .map_err(|e| format!("header: {e}"))?;
    if &bytes[..8] != MAGIC {
        return Err("bad magic".into());
    }
    let version = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]);
    if !(OLDEST_FORMAT_VERSION..=FORMAT_VERSION).contains(&version) {
        return Err(format!("format version {version}"));
    }
    Ok(FileHeader {
        version,
        seq: read_u64(&bytes, 16),
        layout_hash: read_u64(&bytes, 24),
        capacity: read_u64(&bytes, 32),
        slots: read_u64(&bytes, 40),
        payload_len: read_u64(&bytes, 48),
        from: read_u64(&bytes, 56),
        cut: read_u64(&bytes, 64),
        oldest: read_u64(&bytes, 72),
    })
}

/// Checks a file's length, trailer and CRC; returns its header.
fn verify(path: &Path) -> Result<FileHeader, String> {
    let header = read_header(path)?;
    let mut file = File::open(path).map_err(|e| e.to_string())?;
    let len = file.metadata().map_err(|e| e.to_string())?.len();
    if len < HEADER_LEN + TRAILER_LEN {
        return Err(format!("{len} bytes is too short"));
    }
    let body = len - TRAILER_LEN;
    let count = header
        .cut
        .checked_sub(header.from)
        .ok_or("cut before from")?;
    let live = header
        .cut
        .checked_sub(header.oldest)
        .ok_or("cut before oldest")?;
    let expected_min =
        HEADER_LEN + count * (RECORD_META_LEN + header.payload_len) + live * STATE_ENTRY_LEN;
    if body < expected_min {
        return Err(format!("{len} bytes cannot hold {count} records"));
    }
    let mut reader = BufReader::with_capacity(1 << 20, &mut file);
    let mut crc = crc32fast::Hasher::new();
    let mut remaining = body;
    let mut buf = vec![0u8; 1 << 20];
    while remaining > 0 {
        let take = remaining.min(buf.len() as u64) as usize;
        reader
            .read_exact(&mut buf[..take])
            .map_err(|e| format!("body: {e}"))?;
        crc.update(&buf[..take]);
        remaining -= take as u64;
    }
    let mut trailer = [0u8; TRAILER_LEN as usize];
    reader
        .read_exact(&mut trailer)
        .map_err(|e| format!("trailer: {e}"))?;
    let stored = u32::from_le_bytes([trailer[0], trailer[1], trailer[2], trailer[3]]);
    let total = read_u64(&trailer, 8);
    if &trailer[16..24] != END_MAGIC || total != len {
        return Err("trailer does not close the file".into());
    }
    let computed = crc.finalize();
    if stored != computed {
        return Err(format!(
            "checksum {computed:#010x} != stored {stored:#010x}"
        ));
    }
    Ok(header)
}

/// What a restore found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RestoreInfo {
    /// The checkpoint restored.
    pub seq: u64,
    /// Its cut (the restored table's `next_id`).
    pub cut: u64,
    /// Its oldest live step.
    pub oldest: u64,
    /// Newer checkpoint files skipped as torn or unchained.
    pub skipped: usize,
}

/// Restores the newest complete checkpoint of `dir` into a new table, or None when there
/// is none. Torn files are skipped with a warning.
pub fn restore(
    dir: &Path,
    spec: EnvSpec,
    config: &ReplayConfig,
) -> Result<Option<(Table, RestoreInfo)>, CheckpointError> {
    let files = list(dir)?;
    let mut verified: Vec<Option<Result<FileHeader, String>>> = vec![None; files.len()];
    let mut check = |index: usize| -> Result<FileHeader, String> {
        verified[index]
            .get_or_insert_with(|| verify(&files[index].1))
            .clone()
    };
    let mut skipped = 0;
    for candidate in (0..files.len()).rev() {
        let path = &files[candidate].1;
        let header = match check(candidate) {
            Ok(header) => header,
            Err(why) => {
                tracing::warn!(path = %path.display(), %why, "skipping torn replay checkpoint");
                skipped += 1;
                continue;
            }
        };
        // The chain: files back from the candidate whose ranges meet end to start.
        let mut chain = vec![(candidate, header)];
        let mut need = header.from;
        let mut index = candidate;
        let mut complete = true;
        while need > header.oldest {
            if index == 0 {
                complete = false;
                break;
            }
            index -= 1;
            match check(index) {
                Ok(h) if h.cut == need => {
                    need = h.from;
                    chain.push((index, h));
                }
                Ok(h) if h.cut < need => {
                    complete = false;
                    break;
                }
                Ok(_) => {}
                Err(why) => {
                    tracing::warn!(path = %files[index].1.display(), %why, "torn replay checkpoint in a chain");
                    complete = false;
                    break;
                }
            }
        }
        if !complete {
            tracing::warn!(path = %path.display(), "replay checkpoint chain is incomplete; trying an older one");
            skipped += 1;
            continue;
        }
        chain.reverse();
        let table = Table::new(spec, config)?;
        for (what, found, expected) in [
            ("layout hash", header.layout_hash, spec.layout_hash),
            ("capacity", header.capacity, table.geometry.capacity),
            ("ring slots", header.slots, table.geometry.slots),
            (
                "payload bytes",
                header.payload_len,
                table.layout.total as u64,
            ),
        ] {
            if found != expected {
                return Err(CheckpointError::Incompatible {
                    path: path.clone(),
                    what,
                    found,
                    expected,
                });
            }
        }
        load(&table, &files, &chain, &header)?;
        let info = RestoreInfo {
            seq: header.seq,
            cut: header.cut,
            oldest: header.oldest,
            skipped,
        };
        tracing::info!(
            seq = info.seq,
            steps = header.cut - header.oldest,
            cut = info.cut,
            skipped,
            "restored replay checkpoint"
        );
        return Ok(Some((table, info)));
    }
    Ok(None)
}

/// A little-endian reader.
pub(crate) struct Reader<R: Read> {
    pub(crate) inner: R,
}

impl<R: Read> Reader<R> {
    pub(crate) fn bytes<const N: usize>(&mut self) -> std::io::Result<[u8; N]> {
        let mut b = [0u8; N];
        self.inner.read_exact(&mut b)?;
        Ok(b)
    }
    pub(crate) fn u32(&mut self) -> std::io::Result<u32> {
        Ok(u32::from_le_bytes(self.bytes()?))
    }
    pub(crate) fn u64(&mut self) -> std::io::Result<u64> {
        Ok(u64::from_le_bytes(self.bytes()?))
    }
    pub(crate) fn f32(&mut self) -> std::io::Result<f32> {
        Ok(f32::from_le_bytes(self.bytes()?))
    }
    pub(crate) fn f64(&mut self) -> std::io::Result<f64> {
        Ok(f64::from_le_bytes(self.bytes()?))
    }
}

/// Fills a fresh table from a verified chain ending in the checkpoint `last`.
fn load(
    table: &Table,
    files: &[(u64, PathBuf)],
    chain: &[(usize, FileHeader)],
    last: &FileHeader,
) -> Result<(), CheckpointError> {
    let payload_len = table.layout.total;
    let live_table = |path: &Path, id: u64| CheckpointError::RestoreIntoLiveTable {
        path: path.to_path_buf(),
        id,
    };
    let first_path = &files[chain[0].0].1;
    let mut restore = table
        .restore()
        .ok_or_else(|| live_table(first_path, last.oldest))?;
    for (index, header) in chain {
        let path = &files[*index].1;
        let file = File::open(path).map_err(io(path))?;
        let mut r = Reader {
            inner: BufReader::with_capacity(1 << 20, file),
        };
        let skip = last
            .oldest
            .saturating_sub(header.from)
            .min(header.cut - header.from);
        let skip_bytes = skip * (RECORD_META_LEN + last.payload_len);
        r.inner
            .seek(SeekFrom::Start(HEADER_LEN + skip_bytes))
            .map_err(io(path))?;
        for id in header.from + skip..header.cut {
            let meta = read_step_meta(&mut r, id).map_err(io(path))?;
            restore
                .record(id, meta, |record| {
                    r.inner.read_exact(&mut record[..payload_len])
                })
                .ok_or_else(|| live_table(path, id))?
                .map_err(io(path))?;
        }
    }
    // The last file's state section.
    let path = &files[chain[chain.len() - 1].0].1;
    let file = File::open(path).map_err(io(path))?;
    let mut r = Reader {
        inner: BufReader::with_capacity(1 << 20, file),
    };
    let records = (last.cut - last.from) * (RECORD_META_LEN + last.payload_len);
    r.inner
        .seek(SeekFrom::Start(HEADER_LEN + records))
        .map_err(io(path))?;
    let durable = read_durable(&mut r, last.cut - last.oldest, last.version).map_err(io(path))?;
    restore.finish(last.cut, durable);
    Ok(())
}

/// Reads the state section [`Checkpointer::write`] wrote after the records, for `live`
/// live steps, in format `version`.
fn read_durable<R: Read>(r: &mut Reader<R>, live: u64, version: u32) -> std::io::Result<Durable> {
    let live = (0..live)
        .map(|_| {
            let [flags, item, _, _] = r.bytes::<4>()?;
            Ok(ItemState {
                flags,
                item: item != 0,
                times_sampled: r.u32()?,
                priority: r.f64()?,
            })
        })
        .collect::<std::io::Result<Vec<_>>>()?;
    let count = r.u64()?;
    let mut episodes = Vec::new();
    for _ in 0..count {
        let actor = r.u32()?;
        let slot = r.u32()?;
        let open = OpenEpisode {
            episode: r.u64()?,
            last_id: r.u64()?,
            last_index: r.u32()?,
        };
        let _ = r.u32()?;
        episodes.push(((actor, slot), open));
    }
    let limiter = LimiterCounters {
        inserts: r.u64()?,
        samples: r.u64()?,
        deletes: r.u64()?,
    };
    let rng = r.u64()?;
    let mut counters = Counters::default();
    let c = &mut counters;
    for v in [
        &mut c.steps_inserted,
        &mut c.items_sampled,
        &mut c.batches,
        &mut c.insert_waits,
        &mut c.sample_waits,
        &mut c.insert_timeouts,
        &mut c.sample_timeouts,
        &mut c.episodes_truncated,
    ] {
        *v = r.u64()?;
    }
    for v in c.rejected.by_reason.iter_mut() {
        *v = r.u64()?;
    }
    let max_priority = r.f64()?;
    let mut closed = Vec::new();
    if version >= 2 {
        let count = r.u64()?;
        for _ in 0..count {
            let actor = r.u32()?;
            let slot = r.u32()?;
            let stream = OpenStream {
                episode: r.u64()?,
                last_index: r.u32()?,
            };
            let _ = r.u32()?;
            closed.push(((actor, slot), stream));
        }
        counters.repeats = r.u64()?;
    }
    Ok(Durable {
        live,
        episodes,
        closed,
        limiter,
        rng,
        counters,
        max_priority,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_names_sort_by_sequence() {
        assert_eq!(file_name(7), "ckpt-0000000007.ckpt");
        assert!(file_name(9) < file_name(10));
    }

    #[test]
    fn garbage_and_missing_folders_are_not_checkpoints() {
        let dir = std::env::temp_dir().join(format!("mmrl-ckpt-unit-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        assert!(list(&dir).unwrap().is_empty());
        fs::create_dir_all(&dir).unwrap();
        fs::write(dir.join("ckpt-0000000001.ckpt"), b"not a checkpoint").unwrap();
        fs::write(dir.join("notes.txt"), b"x").unwrap();
        let files = list(&dir).unwrap();
        assert_eq!(files.len(), 1);
        assert!(verify(&files[0].1).is_err());
        fs::remove_dir_all(&dir).unwrap();
    }
}
