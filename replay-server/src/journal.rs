//! The insert journal: every stored step, appended to `journal-<first id>.log` in the
//! checkpoint folder a fraction of a second after it arrived, so a killed replay server
//! loses only the steps of its last journal period, not everything since its last
//! checkpoint.
//!
//! A journal file is a header (magic, format, layout hash, payload bytes, first step id;
//! CRC-32) followed by chunks, one per append: the steps added since the previous append
//! (each as a checkpoint record: metadata, then payload bytes) and the episodes closed as
//! truncated meanwhile (when it happened, as the table's `next_id`, and the episode's last
//! step), closed by a CRC-32 of the chunk. An append reads the ring under a pin, like a
//! checkpoint, and is fsynced before the next one starts; the insert path does not change.
//!
//! On restore, after the newest complete checkpoint (or into an empty table when there is
//! none), [`replay`] feeds every journaled step from the table's `next_id` on back through
//! the table's insert (episodes, items and evictions follow exactly as they did), applies
//! the truncations where they happened, and stops at the first torn chunk or gap: nothing
//! is stored half-way. Then the files are tidied (the torn tail cut off, unreachable later
//! files removed) so that a new life's steps never mix with an old one's. After each
//! checkpoint the journal starts a new file and removes the files wholly below the older of
//! the last two checkpoints' cuts.
//!
//! Not journaled (lost with a crash since the last checkpoint, as before): sample counts,
//! priorities set by the learner, the rate limiter's sample counter and rejection counters.

use std::collections::VecDeque;
use std::fs::{self, File, OpenOptions};
use std::io::{BufReader, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use mmrl_shared::wire::step_flags;

use crate::checkpoint::{
    CheckpointError, CrcWriter, RECORD_META_LEN, Reader, io, read_step_meta, write_step_record,
};
use crate::table::{StepMeta, Table};

const MAGIC: &[u8; 8] = b"MMRLJNL1";
const FORMAT_VERSION: u32 = 1;
/// Magic, version, reserved, layout hash, payload bytes, first id, then the header's CRC.
const HEADER_LEN: u64 = 8 + 4 + 4 + 8 * 3 + 4;
const CHUNK_MAGIC: &[u8; 4] = b"JCHK";
/// Magic, step count, truncation count, reserved, first id.
const CHUNK_HEADER_LEN: u64 = 4 + 4 * 3 + 8;
const TRUNCATION_LEN: u64 = 16;
/// Steps per chunk at most (one pin, one copy out of the ring).
const CHUNK_STEPS: u64 = 64;

fn file_name(first: u64) -> String {
    format!("journal-{first:020}.log")
}

/// Journal files of a folder with their first step ids, ascending.
fn list(dir: &Path) -> Result<Vec<(u64, PathBuf)>, CheckpointError> {
    crate::checkpoint::numbered_files(dir, "journal-", ".log")
}

/// Removes every journal file of `dir` (a table that starts empty on purpose).
pub fn clear(dir: &Path) -> Result<(), CheckpointError> {
    for (_, path) in list(dir)? {
        fs::remove_file(&path).map_err(io(&path))?;
    }
    Ok(())
}

/// What one append wrote.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct AppendInfo {
    /// Steps written.
    pub steps: u64,
    /// Truncations written.
    pub truncations: u64,
    /// Bytes added to the file.
    pub bytes: u64,
    /// Steps that left the table before the journal reached them (inserts outran it by a
    /// whole table between two appends); a restore stops before them.
    pub lapped: u64,
    /// The journal pauses (it lapped) until the next checkpoint.
    pub paused: bool,
}

/// Appends a table's new steps to its journal (see the module doc). Attaching one makes
/// the table record its truncations for it.
#[derive(Debug)]
pub struct Journal {
    dir: PathBuf,
    path: PathBuf,
    file: File,
    /// The chunk being encoded.
    chunk: Vec<u8>,
    /// First step id of the current file.
    first: u64,
    /// Next step id to journal.
    next: u64,
    /// Bytes of the current file that hold whole chunks.
    good_len: u64,
    /// Truncations taken from the table but not yet written (a failed append keeps them).
    pending: Vec<(u64, u64)>,
    /// The journal fell a whole table behind: until the next checkpoint nothing it writes
    /// could be restored (a restore stops at the gap), so it writes nothing.
    paused: bool,
    layout_hash: u64,
    payload_len: usize,
}

impl Journal {
    /// Starts journaling `table` into `dir` with a new file from its `next_id` on.
    pub fn start(dir: &Path, table: &Table) -> Result<Self, CheckpointError> {
        fs::create_dir_all(dir).map_err(io(dir))?;
        let next = {
            let mut store = table.store();
            store.log_truncations();
            store.end()
        };
        let layout_hash = table.spec.layout_hash;
        let payload_len = table.layout.total;
        let (path, file) = create(dir, next, layout_hash, payload_len)?;
        Ok(Journal {
            dir: dir.to_path_buf(),
            path,
            file,
            chunk: Vec::new(),
            first: next,
            next,
            good_len: HEADER_LEN,
            pending: Vec::new(),
            paused: false,
            layout_hash,
            payload_len,
        })
    }

    /// First step id of the current file.
    pub fn first(&self) -> u64 {
        self.first
    }

    /// Writes the steps and truncations since the last append, in chunks of at most
    /// [`CHUNK_STEPS`] steps, and fsyncs them. Each chunk's payloads are copied out of the
    /// ring under a pin held only for that copy, so inserts never wait for the disk; when
    /// the disk is slower than the inserts, the steps that left the table first are
    /// skipped (`lapped`). A failed write (a full disk, say) is cut off the file and
    /// retried next time.
    pub fn append(&mut self, table: &Table) -> Result<AppendInfo, CheckpointError> {
        if self.paused {
            // Keep the truncations: those after the next checkpoint's cut are needed then.
            table.store().take_truncations(&mut self.pending);
            return Ok(AppendInfo {
                paused: true,
                ..AppendInfo::default()
            });
        }
        let (first, cut, mut metas) = {
            let mut store = table.store();
            let cut = store.end();
            let first = self.next.max(store.oldest());
            let metas = if first > self.next {
                Vec::new()
            } else {
                store.metas(first..cut)
            };
            store.take_truncations(&mut self.pending);
            (first, cut, metas)
        };
        if first > self.next {
            // Lapped between two appends: what follows the gap cannot be restored until a
            // checkpoint passes it, so writing it would only cost the inserts.
            self.paused = true;
            return Ok(AppendInfo {
                lapped: first - self.next,
                paused: true,
                ..AppendInfo::default()
            });
        }
        if metas.is_empty() && self.pending.is_empty() {
            return Ok(AppendInfo::default());
        }
        // A step truncated after it arrived is journaled as it arrived; its truncation
        // event closes it again on replay, where it happened.
        for &(_, last_id) in &self.pending {
            if let Some(index) = last_id.checked_sub(first)
                && let Some(meta) = metas.get_mut(index as usize)
            {
                meta.flags &= !step_flags::TRUNCATED;
            }
        }
        let mut info = AppendInfo {
            truncations: self.pending.len() as u64,
            ..AppendInfo::default()
        };
        match self.write_chunks(table, first, cut, &metas, &mut info) {
            Ok(()) => {
                self.next = first + info.steps;
                self.good_len += info.bytes;
                self.pending.clear();
                if info.lapped > 0 {
                    self.paused = true;
                    info.paused = true;
                }
                Ok(info)
            }
            Err(err) => {
                // Cut the file back to its whole chunks, so the next append follows the
                // last good one.
                let _ = self.file.set_len(self.good_len);
                let _ = self.file.seek(SeekFrom::Start(self.good_len));
                Err(err)
            }
        }
    }

    fn write_chunks(
        &mut self,
        table: &Table,
        first: u64,
        cut: u64,
        metas: &[StepMeta],
        info: &mut AppendInfo,
    ) -> Result<(), CheckpointError> {
        let payload_len = self.payload_len;
        let mut at = first;
        let mut truncations_written = false;
        while at < cut || !truncations_written {
            // Steps that left the table since the snapshot are skipped. A pin at the
            // oldest step holds an insert back only if more steps than the ring's slack
            // (1/32 of the table) arrive while one chunk is copied.
            let (begin, pin) = {
                let store = table.store();
                let begin = at.max(store.oldest()).min(cut);
                (begin, store.pin(begin))
            };
            if begin > at {
                // Lapped while writing: stop at the gap (see `append`).
                drop(pin);
                info.lapped += begin - at;
                break;
            }
            let end = (begin + CHUNK_STEPS).min(cut);
            let truncations: &[(u64, u64)] = if truncations_written {
                &[]
            } else {
                &self.pending
            };
            self.chunk.clear();
            let mut w = CrcWriter::new(&mut self.chunk);
            let encoded = (|| -> std::io::Result<()> {
                w.bytes(CHUNK_MAGIC)?;
                w.u32((end - begin) as u32)?;
                w.u32(truncations.len() as u32)?;
                w.u32(0)?;
                w.u64(begin)?;
                for &(when, last_id) in truncations {
                    w.u64(when)?;
                    w.u64(last_id)?;
                }
                for id in begin..end {
                    // The pin taken above at `begin` covers every id from there to the cut.
                    let record = pin.record(id);
                    write_step_record(
                        &mut w,
                        &metas[(id - first) as usize],
                        &record[..payload_len],
                    )?;
                }
                Ok(())
            })();
            drop(pin);
            encoded.map_err(io(&self.path))?;
            let crc = w.crc.finalize();
            self.chunk.extend_from_slice(&crc.to_le_bytes());
            self.file.write_all(&self.chunk).map_err(io(&self.path))?;
            info.bytes += self.chunk.len() as u64;
            info.steps += end - begin;
            truncations_written = true;
            at = end;
        }
        self.file.sync_data().map_err(io(&self.path))
    }

    /// Follows the checkpoints (`cuts`: the last two checkpoints' cuts, older first, as
    /// [`crate::checkpoint::Checkpointer::cuts`]): after a new one, a paused journal
    /// resumes at its cut, a new file starts at the next step to journal, and the files
    /// wholly below the older cut (no restore needs them) are removed.
    pub fn follow_checkpoints(&mut self, cuts: [u64; 2]) -> Result<(), CheckpointError> {
        let [older, newest] = cuts;
        if self.paused && newest > self.next {
            self.paused = false;
            self.next = newest;
            self.pending.retain(|&(at, _)| at >= newest);
        }
        if older <= self.first {
            return Ok(());
        }
        if self.next > self.first {
            let (path, file) = create(&self.dir, self.next, self.layout_hash, self.payload_len)?;
            self.path = path;
            self.file = file;
            self.first = self.next;
            self.good_len = HEADER_LEN;
        }
        let files = list(&self.dir)?;
        for pair in files.windows(2) {
            let ((_, path), (successor, _)) = (&pair[0], &pair[1]);
            if *successor <= older && *path != self.path {
                fs::remove_file(path).map_err(io(path))?;
            }
        }
        Ok(())
    }
}

/// Creates `journal-<first>.log` (replacing one of that name) with its header, fsynced.
fn create(
    dir: &Path,
    first: u64,
    layout_hash: u64,
    payload_len: usize,
) -> Result<(PathBuf, File), CheckpointError> {
    let path = dir.join(file_name(first));
    let file = File::create(&path).map_err(io(&path))?;
    let mut w = CrcWriter::new(file);
    (|| -> std::io::Result<()> {
        w.bytes(MAGIC)?;
        w.u32(FORMAT_VERSION)?;
        w.u32(0)?;
        w.u64(layout_hash)?;
        w.u64(payload_len as u64)?;
        w.u64(first)?;
        let crc = w.crc.clone().finalize();
        w.inner.write_all(&crc.to_le_bytes())?;
        w.inner.sync_all()
    })()
    .map_err(io(&path))?;
    if let Ok(folder) = File::open(dir) {
        let _ = folder.sync_all();
    }
    Ok((path, w.inner))
}

/// What to do with the journal files after a replay.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AfterReplay {
    /// Cut the torn tail off and remove the files the replay could not reach (a restore
    /// that goes on journaling).
    Tidy,
    /// Leave every file as it is (an inspection: `mmrl-replay --verify`).
    Keep,
}

/// What a replay applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ReplayInfo {
    /// Steps stored from the journal.
    pub steps: u64,
    /// Truncations applied from the journal.
    pub truncations: u64,
    /// Journal files read.
    pub files: usize,
    /// A torn chunk, a gap or a refused step ended the replay before the journal's end.
    pub stopped_early: bool,
}

/// Why a replay stopped in a file: at `offset` (its whole chunks end there), and whether
/// the rest of that file and the later files are unreachable.
struct Stop {
    offset: u64,
    why: String,
}

/// Replays the journal of `dir` into `table` from its `next_id` on (see the module doc).
pub fn replay(
    dir: &Path,
    table: &Table,
    after: AfterReplay,
) -> Result<ReplayInfo, CheckpointError> {
    let files = list(dir)?;
    let mut info = ReplayInfo::default();
    let mut cuts = VecDeque::new();
    for (index, (first, path)) in files.iter().enumerate() {
        if *first > table.next_id() {
            let why = format!("it starts at step {first}, after step {}", table.next_id());
            stop_at(&files, index, None, &why, after, &mut info)?;
            break;
        }
        info.files += 1;
        match replay_file(path, *first, table, &mut cuts, &mut info)? {
            None => {}
            Some(stop) => {
                stop_at(
                    &files,
                    index,
                    Some(stop.offset),
                    &stop.why,
                    after,
                    &mut info,
                )?;
                break;
            }
        }
    }
    if !files.is_empty() {
        tracing::info!(
            steps = info.steps,
            truncations = info.truncations,
            files = info.files,
            next_id = table.next_id(),
            "replayed the replay journal"
        );
    }
    Ok(info)
}

/// Ends a replay in file `index` (at `offset` within it, or before it when None).
fn stop_at(
    files: &[(u64, PathBuf)],
    index: usize,
    offset: Option<u64>,
    why: &str,
    after: AfterReplay,
    info: &mut ReplayInfo,
) -> Result<(), CheckpointError> {
    info.stopped_early = true;
    tracing::warn!(path = %files[index].1.display(), %why, "the replay journal ends here");
    if after == AfterReplay::Keep {
        return Ok(());
    }
    let later = match offset {
        Some(offset) => {
            let path = &files[index].1;
            let file = OpenOptions::new()
                .write(true)
                .open(path)
                .map_err(io(path))?;
            file.set_len(offset).map_err(io(path))?;
            file.sync_all().map_err(io(path))?;
            index + 1
        }
        None => index,
    };
    for (_, path) in &files[later..] {
        fs::remove_file(path).map_err(io(path))?;
    }
    Ok(())
}

/// Replays one file; Some(stop) when the replay must end in it.
fn replay_file(
    path: &Path,
    first: u64,
    table: &Table,
    cuts: &mut VecDeque<(u64, u64)>,
    info: &mut ReplayInfo,
) -> Result<Option<Stop>, CheckpointError> {
    let file = File::open(path).map_err(io(path))?;
    let len = file.metadata().map_err(io(path))?.len();
    let mut r = Reader {
        inner: BufReader::with_capacity(1 << 20, file),
    };
    let mut header = [0u8; HEADER_LEN as usize];
    if r.inner.read_exact(&mut header).is_err() {
        return Ok(Some(Stop {
            offset: 0,
            why: "its header is torn".into(),
        }));
    }
    let field = |at: usize| u64::from_le_bytes(header[at..at + 8].try_into().unwrap_or([0; 8]));
    let stored_crc = u32::from_le_bytes(header[40..44].try_into().unwrap_or([0; 4]));
    let torn_header =
        &header[..8] != MAGIC || crc32fast::hash(&header[..40]) != stored_crc || field(32) != first;
    if torn_header {
        return Ok(Some(Stop {
            offset: 0,
            why: "its header is torn".into(),
        }));
    }
    let version = u32::from_le_bytes(header[8..12].try_into().unwrap_or([0; 4]));
    for (what, found, expected) in [
        (
            "journal format",
            u64::from(version),
            u64::from(FORMAT_VERSION),
        ),
        ("layout hash", field(16), table.spec.layout_hash),
        ("payload bytes", field(24), table.layout.total as u64),
    ] {
        if found != expected {
            return Err(CheckpointError::Incompatible {
                path: path.to_path_buf(),
                what,
                found,
                expected,
            });
        }
    }
    let payload_len = table.layout.total;
    let record_len = RECORD_META_LEN + payload_len as u64;
    let mut offset = HEADER_LEN;
    let mut chunk = Vec::new();
    while offset < len {
        let torn = |why: &str| {
            Ok(Some(Stop {
                offset,
                why: format!("torn chunk at byte {offset}: {why}"),
            }))
        };
        let mut head = [0u8; CHUNK_HEADER_LEN as usize];
        if r.inner.read_exact(&mut head).is_err() {
            return torn("short header");
        }
        if &head[..4] != CHUNK_MAGIC {
            return torn("bad magic");
        }
        let word = |at: usize| u32::from_le_bytes(head[at..at + 4].try_into().unwrap_or([0; 4]));
        let (steps, truncations) = (u64::from(word(4)), u64::from(word(8)));
        let chunk_first = u64::from_le_bytes(head[16..24].try_into().unwrap_or([0; 8]));
        let body = truncations * TRUNCATION_LEN + steps * record_len;
        if offset + CHUNK_HEADER_LEN + body + 4 > len {
            return torn("the file ends inside it");
        }
        if truncations == 0 && chunk_first + steps < table.next_id() {
            // Wholly inside the restored checkpoint: nothing in it can apply.
            if r.inner.seek_relative(body as i64 + 4).is_err() {
                return torn("short body");
            }
            offset += CHUNK_HEADER_LEN + body + 4;
            continue;
        }
        chunk.resize(body as usize + 4, 0);
        if r.inner.read_exact(&mut chunk).is_err() {
            return torn("short body");
        }
        let mut crc = crc32fast::Hasher::new();
        crc.update(&head);
        crc.update(&chunk[..body as usize]);
        let stored = u32::from_le_bytes(chunk[body as usize..].try_into().unwrap_or([0; 4]));
        if crc.finalize() != stored {
            return torn("checksum mismatch");
        }
        if let Some(why) = apply_chunk(table, chunk_first, steps, truncations, &chunk, cuts, info) {
            return Ok(Some(Stop {
                offset,
                why: format!("chunk at byte {offset}: {why}"),
            }));
        }
        offset += CHUNK_HEADER_LEN + body + 4;
    }
    Ok(None)
}

/// Applies one verified chunk; Some(why) when the replay must stop before it ends.
fn apply_chunk(
    table: &Table,
    first: u64,
    steps: u64,
    truncations: u64,
    chunk: &[u8],
    cuts: &mut VecDeque<(u64, u64)>,
    info: &mut ReplayInfo,
) -> Option<String> {
    let payload_len = table.layout.total;
    let mut r = Reader { inner: chunk };
    for _ in 0..truncations {
        let at = r.u64().ok()?;
        let last_id = r.u64().ok()?;
        cuts.push_back((at, last_id));
    }
    // Truncations that happened when the table's next id was `next`: a truncation before
    // the restored cut is in the checkpoint already; one at the cut may or may not be, and
    // closing an episode that is no longer open changes nothing. The queue lives across
    // chunks: an append's truncations come with its first chunk.
    let apply_cuts = |next: u64, cuts: &mut VecDeque<(u64, u64)>, info: &mut ReplayInfo| {
        while let Some(&(at, last_id)) = cuts.front() {
            if at > next {
                break;
            }
            cuts.pop_front();
            if at == next && table.close_restored(last_id) {
                info.truncations += 1;
            }
        }
    };
    for index in 0..steps {
        let id = first + index;
        let meta = match read_step_meta(&mut r, id) {
            Ok(meta) => meta,
            Err(err) => return Some(format!("step {id}: {err}")),
        };
        let Some(payload) = r.inner.get(..payload_len) else {
            return Some(format!("step {id}: short payload"));
        };
        r.inner = &r.inner[payload_len..];
        let next = table.next_id();
        if id < next {
            continue;
        }
        if id > next {
            return Some(format!("a gap: step {id} after step {next}"));
        }
        apply_cuts(id, cuts, info);
        let header = meta.header(table.spec.layout_hash, meta.flags);
        match table.insert_restored(&header, payload) {
            Ok(stored) if stored == id => info.steps += 1,
            Ok(stored) => return Some(format!("step {id} was stored as {stored}")),
            Err(err) => return Some(format!("step {id} was refused: {err}")),
        }
    }
    apply_cuts(table.next_id(), cuts, info);
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_names_sort_by_first_step() {
        assert_eq!(file_name(7), "journal-00000000000000000007.log");
        assert!(file_name(999) < file_name(1000));
    }
}
