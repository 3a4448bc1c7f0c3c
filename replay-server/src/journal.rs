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

use std::fs::{self, File, OpenOptions};
use std::io::{BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use mmrl_shared::wire::{SCHEMA_VERSION, StepHeader, step_flags};

use crate::checkpoint::{
    CheckpointError, CrcWriter, RECORD_META_LEN, Reader, io, read_step_meta, write_step_record,
};
use crate::table::Table;

const MAGIC: &[u8; 8] = b"MMRLJNL1";
const FORMAT_VERSION: u32 = 1;
/// Magic, version, reserved, layout hash, payload bytes, first id, then the header's CRC.
const HEADER_LEN: u64 = 8 + 4 + 4 + 8 * 3 + 4;
const CHUNK_MAGIC: &[u8; 4] = b"JCHK";
/// Magic, step count, truncation count, reserved, first id.
const CHUNK_HEADER_LEN: u64 = 4 + 4 * 3 + 8;
const TRUNCATION_LEN: u64 = 16;
/// Records between two moves of the append's pin.
const REPIN_EVERY: usize = 256;

fn file_name(first: u64) -> String {
    format!("journal-{first:020}.log")
}

/// Journal files of a folder with their first step ids, ascending.
fn list(dir: &Path) -> Result<Vec<(u64, PathBuf)>, CheckpointError> {
    let mut files = Vec::new();
    let entries = match fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(err) if err.kind() == std::io::ErrorKind::NotFound => return Ok(files),
        Err(err) => return Err(io(dir)(err)),
    };
    for entry in entries {
        let entry = entry.map_err(io(dir))?;
        let name = entry.file_name();
        if let Some(first) = name
            .to_string_lossy()
            .strip_prefix("journal-")
            .and_then(|rest| rest.strip_suffix(".log"))
            .and_then(|digits| digits.parse::<u64>().ok())
        {
            files.push((first, entry.path()));
        }
    }
    files.sort();
    Ok(files)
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
}

/// Appends a table's new steps to its journal (see the module doc). Attaching one makes
/// the table record its truncations for it.
#[derive(Debug)]
pub struct Journal {
    dir: PathBuf,
    path: PathBuf,
    file: BufWriter<File>,
    /// First step id of the current file.
    first: u64,
    /// Next step id to journal.
    next: u64,
    /// Bytes of the current file that hold whole chunks.
    good_len: u64,
    /// Truncations taken from the table but not yet written (a failed append keeps them).
    pending: Vec<(u64, u64)>,
    layout_hash: u64,
    payload_len: usize,
}

impl Journal {
    /// Starts journaling `table` into `dir` with a new file from its `next_id` on.
    pub fn start(dir: &Path, table: &Table) -> Result<Self, CheckpointError> {
        fs::create_dir_all(dir).map_err(io(dir))?;
        let next = {
            let mut state = table.lock();
            state.truncations = Some(Vec::new());
            state.next_id
        };
        let layout_hash = table.spec.layout_hash;
        let payload_len = table.layout.total;
        let (path, file) = create(dir, next, layout_hash, payload_len)?;
        Ok(Journal {
            dir: dir.to_path_buf(),
            path,
            file,
            first: next,
            next,
            good_len: HEADER_LEN,
            pending: Vec::new(),
            layout_hash,
            payload_len,
        })
    }

    /// First step id of the current file.
    pub fn first(&self) -> u64 {
        self.first
    }

    /// Writes the steps and truncations since the last append as one chunk and fsyncs it.
    /// A failed write (a full disk, say) is cut off the file and retried next time.
    pub fn append(&mut self, table: &Table) -> Result<AppendInfo, CheckpointError> {
        let (first, metas, lapped, pin) = {
            let mut state = table.lock();
            let cut = state.next_id;
            let oldest = table.oldest(&state);
            let first = self.next.max(oldest);
            let mut metas: Vec<_> = (first..cut).map(|id| state.meta[table.slot(id)]).collect();
            if let Some(taken) = state.truncations.as_mut() {
                self.pending.append(taken);
            }
            // A step truncated after it arrived is journaled as it arrived; its truncation
            // event (in this chunk) closes it again on replay, where it happened.
            for &(_, last_id) in &self.pending {
                if let Some(index) = last_id.checked_sub(first)
                    && let Some(meta) = metas.get_mut(index as usize)
                {
                    meta.flags &= !step_flags::TRUNCATED;
                }
            }
            let pin = table.pin(&mut state, first);
            (first, metas, first - self.next, pin)
        };
        if metas.is_empty() && self.pending.is_empty() {
            table.unpin(pin);
            return Ok(AppendInfo::default());
        }
        let result = self.write_chunk(table, first, &metas, pin);
        table.unpin(pin);
        match result {
            Ok(bytes) => {
                let info = AppendInfo {
                    steps: metas.len() as u64,
                    truncations: self.pending.len() as u64,
                    bytes,
                    lapped,
                };
                self.next = first + metas.len() as u64;
                self.good_len += bytes;
                self.pending.clear();
                Ok(info)
            }
            Err(err) => {
                // Drop what the failed write buffered and cut the file back to its whole
                // chunks, so the next append follows the last good one.
                let file = self.file.get_mut();
                let _ = file.set_len(self.good_len);
                let _ = file.seek(SeekFrom::Start(self.good_len));
                let reopened = OpenOptions::new()
                    .append(true)
                    .open(&self.path)
                    .map_err(io(&self.path))?;
                self.file = BufWriter::with_capacity(1 << 20, reopened);
                Err(err)
            }
        }
    }

    fn write_chunk(
        &mut self,
        table: &Table,
        first: u64,
        metas: &[crate::table::StepMeta],
        pin: u64,
    ) -> Result<u64, CheckpointError> {
        let payload_len = self.payload_len;
        let mut w = CrcWriter::new(&mut self.file);
        let pending = &self.pending;
        (|| -> std::io::Result<()> {
            w.bytes(CHUNK_MAGIC)?;
            w.u32(metas.len() as u32)?;
            w.u32(pending.len() as u32)?;
            w.u32(0)?;
            w.u64(first)?;
            for &(at, last_id) in pending {
                w.u64(at)?;
                w.u64(last_id)?;
            }
            for (index, meta) in metas.iter().enumerate() {
                let id = first + index as u64;
                // SAFETY: the pin (moved forward only past written records) keeps every id
                // from here to the append's cut in its slot.
                let record = unsafe { table.ring.record(table.slot(id)) };
                write_step_record(&mut w, meta, &record[..payload_len])?;
                if index % REPIN_EVERY == REPIN_EVERY - 1 {
                    table.repin(pin, id + 1);
                }
            }
            let crc = w.crc.clone().finalize();
            w.inner.write_all(&crc.to_le_bytes())
        })()
        .map_err(io(&self.path))?;
        let bytes = w.written + 4;
        self.file.flush().map_err(io(&self.path))?;
        self.file.get_ref().sync_data().map_err(io(&self.path))?;
        Ok(bytes)
    }

    /// Starts a new file at the next step to journal and removes the files wholly below
    /// `floor` (the older of the last two checkpoints' cuts: no restore needs them).
    pub fn rotate(&mut self, floor: u64) -> Result<(), CheckpointError> {
        self.file.flush().map_err(io(&self.path))?;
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
            if *successor <= floor && *path != self.path {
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
) -> Result<(PathBuf, BufWriter<File>), CheckpointError> {
    let path = dir.join(file_name(first));
    let file = File::create(&path).map_err(io(&path))?;
    let mut w = CrcWriter::new(BufWriter::with_capacity(1 << 20, file));
    (|| -> std::io::Result<()> {
        w.bytes(MAGIC)?;
        w.u32(FORMAT_VERSION)?;
        w.u32(0)?;
        w.u64(layout_hash)?;
        w.u64(payload_len as u64)?;
        w.u64(first)?;
        let crc = w.crc.clone().finalize();
        w.inner.write_all(&crc.to_le_bytes())?;
        w.inner.flush()?;
        w.inner.get_ref().sync_all()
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
    for (index, (first, path)) in files.iter().enumerate() {
        if *first > table.next_id() {
            let why = format!("it starts at step {first}, after step {}", table.next_id());
            stop_at(&files, index, None, &why, after, &mut info)?;
            break;
        }
        info.files += 1;
        match replay_file(path, *first, table, &mut info)? {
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
    if info.steps > 0 || info.truncations > 0 {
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
        if chunk_first + steps < table.next_id() {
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
        if let Some(why) = apply_chunk(table, chunk_first, steps, truncations, &chunk, info) {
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
    info: &mut ReplayInfo,
) -> Option<String> {
    let payload_len = table.layout.total;
    let mut r = Reader { inner: chunk };
    let mut cuts = Vec::with_capacity(truncations as usize);
    for _ in 0..truncations {
        let at = r.u64().ok()?;
        let last_id = r.u64().ok()?;
        cuts.push((at, last_id));
    }
    let mut cuts = cuts.into_iter().peekable();
    // Truncations that happened when the table's next id was `next`: a truncation before
    // the restored cut is in the checkpoint already; one at the cut may or may not be, and
    // closing an episode that is no longer open changes nothing.
    let mut apply_cuts = |next: u64, info: &mut ReplayInfo| {
        while let Some(&(at, last_id)) = cuts.peek() {
            if at > next {
                break;
            }
            cuts.next();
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
        apply_cuts(id, info);
        let header = StepHeader {
            schema_version: SCHEMA_VERSION,
            actor: meta.actor,
            env_slot: meta.env_slot,
            step_index: meta.step_index,
            episode: meta.episode,
            policy_version: meta.policy_version,
            layout_hash: table.spec.layout_hash,
            reward: meta.reward,
            discount: meta.discount,
            flags: meta.flags,
            reserved: [0; 7],
        };
        match table.insert_restored(&header, payload) {
            Ok(stored) if stored == id => info.steps += 1,
            Ok(stored) => return Some(format!("step {id} was stored as {stored}")),
            Err(err) => return Some(format!("step {id} was refused: {err}")),
        }
    }
    apply_cuts(table.next_id(), info);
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
