//! Disk-backed episode replay (reference notes §3) with bounded memory.
//!
//! Every completed episode is written to its own file in the replay folder, atomically (temp
//! file, fsync, rename, fsync of the folder), so a crash at any moment leaves only whole
//! episodes; leftover temp files are removed on open. Files are raw little-endian arrays at
//! fixed offsets, and sampling reads exactly the byte ranges of each 50-step window with
//! positioned reads (`pread`), so the process keeps only an index of episodes in memory: a
//! 1M-step pixel replay (12 GB of frames) costs a few MB of RAM plus whatever page cache the OS
//! chooses to keep.
//!
//! Eviction beyond capacity drops episodes from the index at once but deletes their files only
//! once the latest durable checkpoint no longer references them ([`Replay::checkpointed`]), so a
//! run killed after an eviction resumes with exactly the checkpoint's episodes ([`Replay::open_at`]).
//! Ids are consecutive and evicted oldest first, so the evicted-but-kept files are the id range
//! below the index: no list of them is kept, and the disk holds at most the checkpoint's episodes
//! besides the index.
//!
//! Alignment (DreamerV2): entry t holds o_t, the action a_t that led to o_t (zeros at t = 0),
//! the reward r_t received on entering o_t (0 at t = 0), the discount, and the policy context
//! (a skill) a_t was chosen with (entry 0: the episode's first; none for most runs:
//! `context_dim` 0). Sampling: an episode
//! uniformly over episodes, a start uniformly in [0, entries − length], `is_first` only at the
//! window's first step; episodes with fewer than `minlen` steps are not sampled.

use std::collections::VecDeque;
use std::fs::{self, File};
#[cfg(unix)]
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use crate::files::atomic_write;
use anyhow::{bail, Context, Result};
use reverie_nn::Rng;

/// Format 2 adds `context_dim` to the header and the context array after the discounts; format 1
/// files (no context) are still read.
const MAGIC: &[u8; 8] = b"RVREPLY2";
const MAGIC_V1: &[u8; 8] = b"RVREPLY1";
const HEADER: usize = 8 + 4 * 7;
const HEADER_V1: usize = 8 + 4 * 6;

/// What one replay entry holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ReplaySpec {
    /// H, W, C of u8 frames (0s without pixels).
    pub pixels: (usize, usize, usize),
    pub state_dim: usize,
    pub action_dim: usize,
    pub context_dim: usize,
}

impl ReplaySpec {
    pub fn pixel_len(&self) -> usize {
        self.pixels.0 * self.pixels.1 * self.pixels.2
    }
}

/// An episode being collected (entries, not transitions: `len()` = steps + 1).
#[derive(Clone, Debug, Default)]
pub struct Episode {
    pub pixels: Vec<u8>,
    pub state: Vec<f32>,
    pub action: Vec<f32>,
    pub reward: Vec<f32>,
    pub discount: Vec<f32>,
    pub context: Vec<f32>,
}

impl Episode {
    pub fn len(&self) -> usize {
        self.reward.len()
    }
    pub fn is_empty(&self) -> bool {
        self.reward.is_empty()
    }
    /// Appends one entry.
    pub fn push(
        &mut self,
        pixels: &[u8],
        state: &[f32],
        action: &[f32],
        reward: f32,
        discount: f32,
        context: &[f32],
    ) {
        self.pixels.extend_from_slice(pixels);
        self.state.extend_from_slice(state);
        self.action.extend_from_slice(action);
        self.reward.push(reward);
        self.discount.push(discount);
        self.context.extend_from_slice(context);
    }
}

#[derive(Clone, Debug)]
struct EpisodeFile {
    id: u64,
    entries: usize,
    path: PathBuf,
    /// Header bytes (the format's).
    header: usize,
}

/// A sampled batch in host memory, batch-major (B, T, ...). Pixels stay u8 HWC.
#[derive(Clone, Debug)]
pub struct RawBatch {
    pub batch: usize,
    pub length: usize,
    pub pixels: Vec<u8>,
    pub state: Vec<f32>,
    pub action: Vec<f32>,
    pub reward: Vec<f32>,
    pub is_first: Vec<f32>,
    /// (B, T, context_dim), empty without a context.
    pub context: Vec<f32>,
}

pub struct Replay {
    dir: PathBuf,
    spec: ReplaySpec,
    capacity: usize,
    minlen: usize,
    episodes: VecDeque<EpisodeFile>,
    steps: usize,
    next_id: u64,
    /// Files with ids in `disk_first..first_id()` were evicted but may still be on disk.
    disk_first: u64,
    /// First id the latest checkpoint indexes: its files are kept. None: no checkpoint.
    pinned: Option<u64>,
}

/// Byte offsets of pixels, states, actions, rewards, discounts, contexts and the file's end.
fn offsets(spec: &ReplaySpec, n: usize, header: usize) -> [usize; 7] {
    let px = header;
    let st = px + n * spec.pixel_len();
    let ac = st + 4 * n * spec.state_dim;
    let rw = ac + 4 * n * spec.action_dim;
    let dc = rw + 4 * n;
    let cx = dc + 4 * n;
    [px, st, ac, rw, dc, cx, cx + 4 * n * spec.context_dim]
}

fn f32_bytes(v: &[f32]) -> impl Iterator<Item = u8> + '_ {
    v.iter().flat_map(|x| x.to_le_bytes())
}

fn read_f32s(f: &File, off: usize, n: usize, out: &mut Vec<f32>) -> Result<()> {
    let mut buf = vec![0u8; 4 * n];
    f.read_exact_at(&mut buf, off as u64)?;
    out.extend(
        buf.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
    );
    Ok(())
}

impl Replay {
    /// Opens (or creates) the replay in `dir`, indexing the episodes already there (the newest
    /// within capacity; nothing is deleted but interrupted temp files).
    pub fn open(dir: &Path, spec: ReplaySpec, capacity: usize, minlen: usize) -> Result<Self> {
        let found = Self::scan(dir, &spec)?;
        let next_id = found.last().map_or(0, |e| e.id + 1);
        let mut r = Self::with_index(dir, spec, capacity, minlen, found, next_id);
        r.evict();
        Ok(r)
    }

    /// Opens the replay as a checkpoint recorded it: the index is exactly the episodes
    /// `first_id..next_id` (with `first_id` None, from checkpoints that did not record it: those
    /// below `next_id` within capacity). Files from `next_id` on, stored after the checkpoint, are
    /// deleted; older ones stay until the next [`Replay::checkpointed`].
    pub fn open_at(
        dir: &Path,
        spec: ReplaySpec,
        capacity: usize,
        minlen: usize,
        first_id: Option<u64>,
        next_id: u64,
    ) -> Result<Self> {
        let mut found = Self::scan(dir, &spec)?;
        while found.last().is_some_and(|e| e.id >= next_id) {
            let e = found.pop().unwrap();
            fs::remove_file(&e.path)?;
        }
        let disk_first = found.first().map_or(next_id, |e| e.id);
        let first = first_id.unwrap_or(disk_first);
        found.retain(|e| e.id >= first);
        if found.len() as u64 != next_id.saturating_sub(first) {
            bail!(
                "{}: the checkpoint indexes episodes {first}..{next_id}, {} of them are on disk",
                dir.display(),
                found.len()
            );
        }
        let mut r = Self::with_index(dir, spec, capacity, minlen, found, next_id);
        r.disk_first = disk_first;
        r.pinned = first_id;
        if first_id.is_none() {
            r.evict();
        }
        Ok(r)
    }

    /// The episode files in `dir` by id; removes temp files of interrupted writes.
    fn scan(dir: &Path, spec: &ReplaySpec) -> Result<Vec<EpisodeFile>> {
        fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let mut found = Vec::new();
        for e in fs::read_dir(dir)? {
            let e = e?;
            let name = e.file_name().to_string_lossy().to_string();
            if name.starts_with('.') && name.ends_with(".tmp") {
                fs::remove_file(e.path())?; // an episode whose write a crash interrupted
                continue;
            }
            let Some(rest) = name
                .strip_prefix("ep_")
                .and_then(|r| r.strip_suffix(".bin"))
            else {
                continue;
            };
            let id: u64 = rest
                .parse()
                .with_context(|| format!("bad replay file {name}"))?;
            let (entries, header) = Self::check_header(&e.path(), spec)?;
            found.push(EpisodeFile {
                id,
                entries,
                path: e.path(),
                header,
            });
        }
        found.sort_by_key(|e| e.id);
        Ok(found)
    }

    fn with_index(
        dir: &Path,
        spec: ReplaySpec,
        capacity: usize,
        minlen: usize,
        found: Vec<EpisodeFile>,
        next_id: u64,
    ) -> Self {
        let disk_first = found.first().map_or(next_id, |e| e.id);
        Replay {
            dir: dir.to_path_buf(),
            spec,
            capacity,
            minlen,
            steps: found.iter().map(|e| e.entries - 1).sum(),
            episodes: found.into(),
            next_id,
            disk_first,
            pinned: None,
        }
    }

    /// Validates an episode file against the run's spec; returns (entries, header bytes).
    fn check_header(path: &Path, spec: &ReplaySpec) -> Result<(usize, usize)> {
        let f = File::open(path)?;
        let mut h = [0u8; HEADER];
        f.read_exact_at(&mut h[..HEADER_V1], 0)
            .with_context(|| format!("reading {}", path.display()))?;
        let header = match &h[..8] {
            m if m == MAGIC => HEADER,
            m if m == MAGIC_V1 => HEADER_V1,
            _ => bail!("{}: not a reverie replay episode", path.display()),
        };
        if header == HEADER {
            f.read_exact_at(&mut h[HEADER_V1..], HEADER_V1 as u64)
                .with_context(|| format!("reading {}", path.display()))?;
        }
        let w =
            |i: usize| u32::from_le_bytes(h[8 + 4 * i..12 + 4 * i].try_into().unwrap()) as usize;
        let got = ReplaySpec {
            pixels: (w(1), w(2), w(3)),
            state_dim: w(4),
            action_dim: w(5),
            context_dim: if header == HEADER { w(6) } else { 0 },
        };
        if got != *spec {
            bail!(
                "{}: episode spec {:?} differs from the run's {:?}",
                path.display(),
                got,
                spec
            );
        }
        let n = w(0);
        let want = offsets(spec, n, header)[6];
        let len = f.metadata()?.len() as usize;
        if len != want {
            bail!("{}: {len} bytes, {want} expected", path.display());
        }
        Ok((n, header))
    }

    pub fn spec(&self) -> &ReplaySpec {
        &self.spec
    }
    pub fn num_episodes(&self) -> usize {
        self.episodes.len()
    }
    /// Agent steps stored (entries − 1 per episode).
    pub fn num_steps(&self) -> usize {
        self.steps
    }
    /// The id the next stored episode gets (the replay position, for checkpoints).
    pub fn next_id(&self) -> u64 {
        self.next_id
    }
    /// The id of the oldest indexed episode (`next_id` when empty), for checkpoints.
    pub fn first_id(&self) -> u64 {
        self.episodes.front().map_or(self.next_id, |e| e.id)
    }
    fn sampleable(&self) -> impl Iterator<Item = &EpisodeFile> {
        let m = self.minlen;
        self.episodes.iter().filter(move |e| e.entries > m)
    }
    /// Whether `length`-step windows can be sampled.
    pub fn can_sample(&self, length: usize) -> bool {
        self.sampleable().any(|e| e.entries >= length)
    }

    /// Stores a completed episode durably (atomic write) and evicts the oldest beyond capacity
    /// (their files are deleted unless the latest checkpoint references them).
    pub fn add_episode(&mut self, ep: &Episode) -> Result<()> {
        let n = ep.len();
        let s = &self.spec;
        if ep.pixels.len() != n * s.pixel_len()
            || ep.state.len() != n * s.state_dim
            || ep.action.len() != n * s.action_dim
            || ep.discount.len() != n
            || ep.context.len() != n * s.context_dim
        {
            bail!("episode arrays do not match the replay spec");
        }
        let mut bytes = Vec::with_capacity(offsets(s, n, HEADER)[6]);
        bytes.extend_from_slice(MAGIC);
        for v in [
            n,
            s.pixels.0,
            s.pixels.1,
            s.pixels.2,
            s.state_dim,
            s.action_dim,
            s.context_dim,
        ] {
            bytes.extend_from_slice(&(v as u32).to_le_bytes());
        }
        bytes.extend_from_slice(&ep.pixels);
        bytes.extend(f32_bytes(&ep.state));
        bytes.extend(f32_bytes(&ep.action));
        bytes.extend(f32_bytes(&ep.reward));
        bytes.extend(f32_bytes(&ep.discount));
        bytes.extend(f32_bytes(&ep.context));
        let id = self.next_id;
        let path = self.path(id);
        atomic_write(&path, &bytes)?;
        self.next_id += 1;
        self.steps += n.saturating_sub(1);
        self.episodes.push_back(EpisodeFile {
            id,
            entries: n,
            path,
            header: HEADER,
        });
        self.evict();
        self.delete_unreferenced()
    }

    /// Drops the oldest episodes beyond capacity from the index (not from disk).
    fn evict(&mut self) {
        while self.steps > self.capacity && self.episodes.len() > 1 {
            let e = self.episodes.pop_front().unwrap();
            self.steps -= e.entries - 1;
        }
    }

    /// To be called once a checkpoint recording the current `first_id`/`next_id` is durable:
    /// evicted files it does not reference are deleted, those it does are kept from now on.
    pub fn checkpointed(&mut self) -> Result<()> {
        self.pinned = Some(self.first_id());
        self.delete_unreferenced()
    }

    fn delete_unreferenced(&mut self) -> Result<()> {
        let end = self.first_id().min(self.pinned.unwrap_or(u64::MAX));
        while self.disk_first < end {
            let p = self.path(self.disk_first);
            match fs::remove_file(&p) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                    return Err(e).with_context(|| format!("evicting {}", p.display()));
                }
                _ => self.disk_first += 1,
            }
        }
        Ok(())
    }

    fn path(&self, id: u64) -> PathBuf {
        self.dir.join(format!("ep_{id:08}.bin"))
    }

    /// Samples `batch` windows of `length` entries (uniform episode, uniform start).
    pub fn sample(&self, rng: &mut Rng, batch: usize, length: usize) -> Result<RawBatch> {
        let eps: Vec<&EpisodeFile> = self.sampleable().filter(|e| e.entries >= length).collect();
        if eps.is_empty() {
            bail!("no episode with {length} entries to sample from");
        }
        let s = self.spec;
        let mut out = RawBatch {
            batch,
            length,
            pixels: Vec::with_capacity(batch * length * s.pixel_len()),
            state: Vec::with_capacity(batch * length * s.state_dim),
            action: Vec::with_capacity(batch * length * s.action_dim),
            reward: Vec::with_capacity(batch * length),
            is_first: Vec::with_capacity(batch * length),
            context: Vec::with_capacity(batch * length * s.context_dim),
        };
        for _ in 0..batch {
            let e = eps[rng.below(eps.len() as u64) as usize];
            let start = rng.below((e.entries - length + 1) as u64) as usize;
            let f = File::open(&e.path).with_context(|| format!("opening {}", e.path.display()))?;
            let [px, st, ac, rw, _, cx, _] = offsets(&s, e.entries, e.header);
            if s.pixel_len() > 0 {
                let mut buf = vec![0u8; length * s.pixel_len()];
                f.read_exact_at(&mut buf, (px + start * s.pixel_len()) as u64)?;
                out.pixels.extend_from_slice(&buf);
            }
            read_f32s(
                &f,
                st + 4 * start * s.state_dim,
                length * s.state_dim,
                &mut out.state,
            )?;
            read_f32s(
                &f,
                ac + 4 * start * s.action_dim,
                length * s.action_dim,
                &mut out.action,
            )?;
            read_f32s(&f, rw + 4 * start, length, &mut out.reward)?;
            read_f32s(
                &f,
                cx + 4 * start * s.context_dim,
                length * s.context_dim,
                &mut out.context,
            )?;
            out.is_first.push(1.0);
            out.is_first.extend(std::iter::repeat_n(0.0, length - 1));
        }
        Ok(out)
    }

    /// Reads a whole stored episode back (tests, open-loop reports).
    pub fn read_episode(&self, index: usize) -> Result<Episode> {
        let e = self.episodes.get(index).context("no such episode")?;
        let s = self.spec;
        let n = e.entries;
        let f = File::open(&e.path)?;
        let [px, st, ac, rw, dc, cx, _] = offsets(&s, n, e.header);
        let mut ep = Episode {
            pixels: vec![0u8; n * s.pixel_len()],
            ..Default::default()
        };
        f.read_exact_at(&mut ep.pixels, px as u64)?;
        read_f32s(&f, st, n * s.state_dim, &mut ep.state)?;
        read_f32s(&f, ac, n * s.action_dim, &mut ep.action)?;
        read_f32s(&f, rw, n, &mut ep.reward)?;
        read_f32s(&f, dc, n, &mut ep.discount)?;
        read_f32s(&f, cx, n * s.context_dim, &mut ep.context)?;
        Ok(ep)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> ReplaySpec {
        ReplaySpec {
            pixels: (2, 2, 3),
            state_dim: 1,
            action_dim: 2,
            context_dim: 3,
        }
    }

    fn episode(id: f32, steps: usize) -> Episode {
        let mut ep = Episode::default();
        for t in 0..=steps {
            let v = (t as u8).wrapping_add(id as u8);
            ep.push(
                &[v; 12],
                &[id * 1000.0 + t as f32],
                &[t as f32, -(t as f32)],
                t as f32,
                1.0,
                &[id, t as f32, 0.5],
            );
        }
        ep
    }

    /// A format-1 file (no context) of `episode(id, steps)` under a context-free spec.
    fn v1_file(path: &Path, id: f32, steps: usize) {
        let ep = episode(id, steps);
        let n = ep.len();
        let mut bytes = MAGIC_V1.to_vec();
        for v in [n, 2, 2, 3, 1, 2] {
            bytes.extend_from_slice(&(v as u32).to_le_bytes());
        }
        bytes.extend_from_slice(&ep.pixels);
        for a in [&ep.state, &ep.action, &ep.reward, &ep.discount] {
            bytes.extend(f32_bytes(a));
        }
        std::fs::write(path, bytes).unwrap();
    }

    #[test]
    fn format_1_episodes_are_still_read() -> Result<()> {
        let dir = tempfile::tempdir()?;
        v1_file(&dir.path().join("ep_00000000.bin"), 4.0, 8);
        let plain = ReplaySpec {
            context_dim: 0,
            ..spec()
        };
        let r = Replay::open(dir.path(), plain, 1000, 5)?;
        let ep = r.read_episode(0)?;
        assert_eq!(ep.state, episode(4.0, 8).state);
        assert!(ep.context.is_empty());
        let b = r.sample(&mut Rng::new(1), 2, 5)?;
        assert!(b.context.is_empty() && b.state.len() == 10);
        // The same file under a spec with a context is refused, naming both specs.
        let e = Replay::open(dir.path(), spec(), 1000, 5).err().unwrap();
        assert!(format!("{e:#}").contains("differs from the run's"), "{e:#}");
        Ok(())
    }

    #[test]
    fn episodes_persist_and_windows_are_aligned() -> Result<()> {
        let dir = tempfile::tempdir()?;
        let mut r = Replay::open(dir.path(), spec(), 1000, 5)?;
        r.add_episode(&episode(1.0, 10))?;
        r.add_episode(&episode(2.0, 3))?; // shorter than minlen: stored, never sampled
        assert_eq!(r.num_steps(), 13);
        drop(r);
        let r = Replay::open(dir.path(), spec(), 1000, 5)?;
        assert_eq!((r.num_episodes(), r.next_id()), (2, 2));
        let mut rng = Rng::new(0);
        let b = r.sample(&mut rng, 8, 6)?;
        for i in 0..8 {
            let st = &b.state[i * 6..(i + 1) * 6];
            assert!(
                st[0] >= 1000.0 && st[0] < 1011.0,
                "only episode 1 is long enough"
            );
            let t0 = st[0] - 1000.0;
            for (k, s) in st.iter().enumerate() {
                assert_eq!(*s, 1000.0 + t0 + k as f32);
                assert_eq!(b.reward[i * 6 + k], t0 + k as f32);
                assert_eq!(b.action[(i * 6 + k) * 2], t0 + k as f32);
                assert_eq!(
                    b.context[(i * 6 + k) * 3..(i * 6 + k + 1) * 3],
                    [1.0, t0 + k as f32, 0.5]
                );
                assert_eq!(
                    b.pixels[(i * 6 + k) * 12],
                    (t0 as u8 + k as u8).wrapping_add(1)
                );
            }
            assert_eq!(b.is_first[i * 6], 1.0);
            assert!(b.is_first[i * 6 + 1..(i + 1) * 6].iter().all(|&x| x == 0.0));
        }
        Ok(())
    }

    #[test]
    fn capacity_evicts_whole_old_episodes_and_temp_files_are_cleaned() -> Result<()> {
        let dir = tempfile::tempdir()?;
        fs::write(dir.path().join(".ep_00000009.bin.tmp"), b"partial")?;
        let mut r = Replay::open(dir.path(), spec(), 25, 1)?;
        assert!(!dir.path().join(".ep_00000009.bin.tmp").exists());
        for i in 0..4 {
            r.add_episode(&episode(i as f32, 10))?;
        }
        assert_eq!((r.num_episodes(), r.num_steps()), (2, 20));
        assert!(!dir.path().join("ep_00000000.bin").exists());
        assert_eq!(r.read_episode(0)?.state[0], 2000.0);
        Ok(())
    }

    #[test]
    fn checkpointed_episodes_outlive_eviction_and_resume_exactly() -> Result<()> {
        let dir = tempfile::tempdir()?;
        let ep = |id: u64| dir.path().join(format!("ep_{id:08}.bin"));
        let mut r = Replay::open(dir.path(), spec(), 25, 1)?;
        for i in 0..2 {
            r.add_episode(&episode(i as f32, 10))?;
        }
        r.checkpointed()?;
        let (first, next) = (r.first_id(), r.next_id());
        for i in 2..4 {
            r.add_episode(&episode(i as f32, 10))?; // evicts 0, then 1, from the index
        }
        assert_eq!((r.first_id(), r.num_episodes()), (2, 2));
        assert!(
            ep(0).exists() && ep(1).exists(),
            "the checkpoint references them"
        );
        drop(r); // killed before the next checkpoint

        let mut r = Replay::open_at(dir.path(), spec(), 25, 1, Some(first), next)?;
        assert_eq!((r.first_id(), r.next_id(), r.num_steps()), (0, 2, 20));
        assert_eq!(r.read_episode(0)?.state[0], 0.0);
        assert!(
            !ep(2).exists() && !ep(3).exists(),
            "stored after the checkpoint"
        );
        for i in 2..4 {
            r.add_episode(&episode(i as f32, 10))?;
        }
        assert!(ep(0).exists() && ep(1).exists());
        r.checkpointed()?;
        assert!(!ep(0).exists() && !ep(1).exists() && ep(2).exists() && ep(3).exists());

        fs::remove_file(ep(2))?;
        let e = Replay::open_at(dir.path(), spec(), 25, 1, Some(2), 4)
            .err()
            .unwrap();
        assert!(format!("{e:#}").contains("on disk"), "{e:#}");
        Ok(())
    }

    #[test]
    fn corrupt_files_are_reported() -> Result<()> {
        let dir = tempfile::tempdir()?;
        let mut r = Replay::open(dir.path(), spec(), 100, 1)?;
        r.add_episode(&episode(0.0, 4))?;
        let p = dir.path().join("ep_00000000.bin");
        let mut bytes = fs::read(&p)?;
        bytes.truncate(bytes.len() - 3);
        fs::write(&p, bytes)?;
        let e = Replay::open(dir.path(), spec(), 100, 1).err().unwrap();
        assert!(format!("{e:#}").contains("bytes"), "{e:#}");
        Ok(())
    }
}
