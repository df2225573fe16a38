//! A poll-based watcher of the files a running graph was started from: each node's executable
//! and config file, for `dexflow run --watch`.
//!
//! There is no thread and no OS notification API: the caller (the supervisor's loop) calls
//! [`FileWatch::poll`] on its own schedule, every 250 ms or so, and each poll reads the metadata
//! of every watched path (`std::fs::metadata`, which follows symbolic links).
//!
//! A file's *identity* is `(device, inode, length, mtime in ns)`. A change is reported once the
//! identity differs from the last one reported (or the one found by [`FileWatch::add`]) and two
//! polls in a row have seen the same new identity. That settling step covers the ways files are
//! replaced:
//!
//! - written to a temporary file, then renamed over the watched path (editors, `cargo`): a new
//!   inode, reported after it has been seen twice;
//! - rewritten in place: a new length or mtime, likewise;
//! - deleted, then created again: a poll that finds no file reports nothing and waits; the new
//!   file is reported once it has settled;
//! - still being written: the length or mtime moves between polls, so nothing is reported until
//!   the writer has stopped for a whole poll interval.
//!
//! For a [`Watched::Config`], a settled change is also compared by content: when the bytes hash
//! to the same value as the last reported content (a `touch`, an editor saving unchanged text,
//! a checkout that rewrites the same file), the new identity is adopted silently. Executables are
//! compared by identity only (a rebuilt binary with the same bytes still counts as a change).
//!
//! Limits: an in-place rewrite that keeps the length within one mtime tick of the file system is
//! not seen, and a writer that pauses for longer than a poll interval mid-write is reported
//! early (the next change is reported in turn once the file settles again).
//!
//! ```
//! use dexflow_runtime::watch::{FileWatch, Watched};
//!
//! let dir = std::env::temp_dir().join(format!("dexflow-doc-watch-{}", std::process::id()));
//! std::fs::create_dir_all(&dir).unwrap();
//! let config = dir.join("cam.yaml");
//! std::fs::write(&config, "width: 640\n").unwrap();
//!
//! let mut watch = FileWatch::new();
//! watch.add("cam", &config, Watched::Config);
//! assert!(watch.poll().is_empty());
//!
//! // An editor saves: a new file renamed over the old one.
//! std::fs::write(dir.join("cam.yaml.tmp"), "width: 1280\n").unwrap();
//! std::fs::rename(dir.join("cam.yaml.tmp"), &config).unwrap();
//! assert!(watch.poll().is_empty()); // seen once: not settled yet
//! let changes = watch.poll(); // seen twice: reported
//! assert_eq!(changes.len(), 1);
//! assert_eq!((changes[0].key.as_str(), changes[0].what), ("cam", Watched::Config));
//! assert!(watch.poll().is_empty()); // reported once
//! std::fs::remove_dir_all(&dir).unwrap();
//! ```

use std::hash::{DefaultHasher, Hasher};
use std::path::{Path, PathBuf};

/// What a watched file is to its node; decides how a change is confirmed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Watched {
    /// The node's executable: any settled change of identity is a change.
    Executable,
    /// The node's config file: a settled change whose content is unchanged is ignored.
    Config,
}

/// A settled change of a watched file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Change {
    /// The key the path was added with (the node id).
    pub key: String,
    /// The watched path.
    pub path: PathBuf,
    /// What the file is to the node.
    pub what: Watched,
}

/// The identity of a file: `(device, inode, length, mtime in ns)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Identity {
    dev: u64,
    ino: u64,
    len: u64,
    mtime_ns: i128,
}

impl Identity {
    /// The identity of the file at `path` (through symbolic links); `None` when there is no
    /// readable file there.
    fn of(path: &Path) -> Option<Self> {
        let meta = std::fs::metadata(path).ok()?;
        #[cfg(unix)]
        {
            use std::os::unix::fs::MetadataExt;
            Some(Identity {
                dev: meta.dev(),
                ino: meta.ino(),
                len: meta.len(),
                mtime_ns: i128::from(meta.mtime()) * 1_000_000_000 + i128::from(meta.mtime_nsec()),
            })
        }
        #[cfg(not(unix))]
        {
            let mtime_ns = meta
                .modified()
                .ok()
                .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
                .map_or(0, |d| d.as_nanos() as i128);
            Some(Identity {
                dev: 0,
                ino: 0,
                len: meta.len(),
                mtime_ns,
            })
        }
    }
}

/// One watched path.
#[derive(Debug)]
struct Entry {
    key: String,
    path: PathBuf,
    what: Watched,
    /// The identity last reported (at first: found by `add`); `None`: there was no file.
    reported: Option<Identity>,
    /// For configs: the hash of the content last reported (at first: found by `add`).
    content: Option<u64>,
    /// The identity the previous poll found.
    previous: Option<Identity>,
}

/// A set of watched paths, each with a key (the node id) and what it is to the node.
///
/// See the [module documentation](self) for what counts as a change.
#[derive(Debug, Default)]
pub struct FileWatch {
    entries: Vec<Entry>,
}

impl FileWatch {
    /// An empty watch.
    pub fn new() -> Self {
        Self::default()
    }

    /// Watches `path` for `key`. The file as it is now (or its absence) is the baseline: only
    /// what changes after this call is reported, so call it right after the node was started
    /// from the file. Adding the same `key` and `what` again replaces that entry (and its
    /// baseline).
    pub fn add(&mut self, key: &str, path: &Path, what: Watched) {
        self.entries.retain(|e| !(e.key == key && e.what == what));
        let identity = Identity::of(path);
        let content = match (what, identity) {
            (Watched::Config, Some(_)) => content_hash(path),
            _ => None,
        };
        self.entries.push(Entry {
            key: key.to_owned(),
            path: path.to_path_buf(),
            what,
            reported: identity,
            content,
            previous: identity,
        });
    }

    /// Stops watching every path of `key`.
    pub fn remove(&mut self, key: &str) {
        self.entries.retain(|e| e.key != key);
    }

    /// The number of watched paths.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether nothing is watched.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Polls every path; returns each whose file changed and has kept the same new identity for
    /// two polls in a row, in the order the paths were added. Each change is reported once.
    /// For configs, a change whose content hashes equal to the last reported content is
    /// ignored.
    pub fn poll(&mut self) -> Vec<Change> {
        let mut changes = Vec::new();
        for e in &mut self.entries {
            let now = Identity::of(&e.path);
            let settled = now.is_some() && now == e.previous;
            e.previous = now;
            if !settled || now == e.reported {
                continue;
            }
            if e.what == Watched::Config {
                let Some(hash) = content_hash(&e.path) else {
                    // Gone or unreadable between the metadata and the read: try again when it
                    // has settled once more.
                    e.previous = None;
                    continue;
                };
                // Read after the metadata: the content may be newer than `now`. Then the next
                // poll sees another identity, settles again and reads the content again.
                e.reported = now;
                if e.content == Some(hash) {
                    continue;
                }
                e.content = Some(hash);
            } else {
                e.reported = now;
            }
            changes.push(Change {
                key: e.key.clone(),
                path: e.path.clone(),
                what: e.what,
            });
        }
        changes
    }
}

/// A hash of the file's bytes; `None` when it cannot be read.
fn content_hash(path: &Path) -> Option<u64> {
    let bytes = std::fs::read(path).ok()?;
    // SipHash with fixed keys: stable within one process, which is all a watch needs.
    let mut h = DefaultHasher::new();
    h.write(&bytes);
    Some(h.finish())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fresh directory under the system temp dir, removed on drop (also when a test fails).
    struct TempDir(PathBuf);

    impl TempDir {
        fn new(name: &str) -> Self {
            let dir =
                std::env::temp_dir().join(format!("dexflow-watch-{}-{name}", std::process::id()));
            let _ = std::fs::remove_dir_all(&dir);
            std::fs::create_dir_all(&dir).unwrap();
            TempDir(dir)
        }

        fn path(&self, name: &str) -> PathBuf {
            self.0.join(name)
        }
    }

    impl Drop for TempDir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    /// Writes `bytes` to a temporary file and renames it over `path` (a new inode).
    fn replace(path: &Path, bytes: &str) {
        let tmp = path.with_extension("tmp");
        std::fs::write(&tmp, bytes).unwrap();
        std::fs::rename(&tmp, path).unwrap();
    }

    fn keys(changes: &[Change]) -> Vec<(&str, Watched)> {
        changes.iter().map(|c| (c.key.as_str(), c.what)).collect()
    }

    /// Polls until something is reported, at most `polls` times; what was reported and after
    /// how many polls.
    fn poll_until(watch: &mut FileWatch, polls: usize) -> (Vec<Change>, usize) {
        for i in 1..=polls {
            let c = watch.poll();
            if !c.is_empty() {
                return (c, i);
            }
        }
        (Vec::new(), polls)
    }

    #[test]
    fn unchanged_files_are_never_reported() {
        let dir = TempDir::new("unchanged");
        std::fs::write(dir.path("exe"), "binary").unwrap();
        std::fs::write(dir.path("cfg.yaml"), "a: 1\n").unwrap();
        let mut w = FileWatch::new();
        w.add("n", &dir.path("exe"), Watched::Executable);
        w.add("n", &dir.path("cfg.yaml"), Watched::Config);
        assert_eq!(w.len(), 2);
        for _ in 0..5 {
            assert!(w.poll().is_empty());
        }
    }

    #[test]
    fn rename_over_is_reported_once_after_it_settles() {
        let dir = TempDir::new("rename");
        let exe = dir.path("exe");
        let cfg = dir.path("cfg.yaml");
        std::fs::write(&exe, "v1").unwrap();
        std::fs::write(&cfg, "a: 1\n").unwrap();
        let mut w = FileWatch::new();
        w.add("a", &exe, Watched::Executable);
        w.add("b", &cfg, Watched::Config);

        replace(&exe, "v2");
        replace(&cfg, "a: 2\n");
        assert!(w.poll().is_empty(), "a first sight is not settled");
        let changes = w.poll();
        assert_eq!(
            keys(&changes),
            [("a", Watched::Executable), ("b", Watched::Config)]
        );
        assert_eq!(changes[0].path, exe);
        assert_eq!(changes[1].path, cfg);
        for _ in 0..3 {
            assert!(w.poll().is_empty(), "reported once");
        }

        // Only the file that changed is reported.
        replace(&cfg, "a: 3\n");
        let (changes, _) = poll_until(&mut w, 4);
        assert_eq!(keys(&changes), [("b", Watched::Config)]);
    }

    #[test]
    fn in_place_rewrite_is_reported() {
        let dir = TempDir::new("in-place");
        let cfg = dir.path("cfg.yaml");
        std::fs::write(&cfg, "a: 1\n").unwrap();
        let mut w = FileWatch::new();
        w.add("n", &cfg, Watched::Config);

        // Same inode, another length.
        std::fs::write(&cfg, "a: 1\nb: 2\n").unwrap();
        assert!(w.poll().is_empty());
        assert_eq!(keys(&w.poll()), [("n", Watched::Config)]);
        assert!(w.poll().is_empty());
    }

    #[test]
    fn a_file_being_written_is_reported_once_it_stops_growing() {
        let dir = TempDir::new("growing");
        let exe = dir.path("exe");
        std::fs::write(&exe, "v1").unwrap();
        let mut w = FileWatch::new();
        w.add("n", &exe, Watched::Executable);

        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .truncate(true)
            .open(&exe)
            .unwrap();
        for chunk in 0..6 {
            use std::io::Write;
            f.write_all(format!("chunk {chunk}\n").as_bytes()).unwrap();
            f.flush().unwrap();
            assert!(
                w.poll().is_empty(),
                "reported while still growing (chunk {chunk})"
            );
        }
        drop(f);
        // The writer stopped before the last poll: the next one sees the same identity again.
        assert_eq!(keys(&w.poll()), [("n", Watched::Executable)]);
        assert!(w.poll().is_empty());
    }

    #[test]
    fn a_transient_missing_file_is_waited_out() {
        let dir = TempDir::new("delete-create");
        let exe = dir.path("exe");
        let cfg = dir.path("cfg.yaml");
        std::fs::write(&exe, "v1").unwrap();
        std::fs::write(&cfg, "a: 1\n").unwrap();
        let mut w = FileWatch::new();
        w.add("e", &exe, Watched::Executable);
        w.add("c", &cfg, Watched::Config);

        std::fs::remove_file(&exe).unwrap();
        std::fs::remove_file(&cfg).unwrap();
        for _ in 0..4 {
            assert!(w.poll().is_empty(), "a missing file is not a change");
        }
        // Created again with other content (other lengths: the inode may be reused).
        std::fs::write(&exe, "version 2").unwrap();
        std::fs::write(&cfg, "a: 2\nb: 3\n").unwrap();
        assert!(w.poll().is_empty());
        assert_eq!(
            keys(&w.poll()),
            [("e", Watched::Executable), ("c", Watched::Config)]
        );
        assert!(w.poll().is_empty());

        // Deleted and created again between two polls, config content unchanged: nothing to do.
        std::fs::remove_file(&cfg).unwrap();
        std::fs::write(&cfg, "a: 2\nb: 3\n").unwrap();
        let (changes, _) = poll_until(&mut w, 4);
        assert!(changes.is_empty(), "{changes:?}");
    }

    #[test]
    fn a_config_rewritten_with_the_same_bytes_is_ignored() {
        let dir = TempDir::new("same-bytes");
        let exe = dir.path("exe");
        let cfg = dir.path("cfg.yaml");
        std::fs::write(&exe, "v1").unwrap();
        std::fs::write(&cfg, "a: 1\n").unwrap();
        let mut w = FileWatch::new();
        w.add("n", &exe, Watched::Executable);
        w.add("n", &cfg, Watched::Config);

        // New inodes, same bytes: the config is unchanged, the executable counts as rebuilt.
        replace(&exe, "v1");
        replace(&cfg, "a: 1\n");
        let (changes, _) = poll_until(&mut w, 4);
        assert_eq!(keys(&changes), [("n", Watched::Executable)]);
        for _ in 0..3 {
            assert!(w.poll().is_empty());
        }

        // Changed, reported, then changed back: the last reported content is what counts.
        replace(&cfg, "a: 2\n");
        assert_eq!(keys(&poll_until(&mut w, 4).0), [("n", Watched::Config)]);
        replace(&cfg, "a: 2\n");
        assert!(poll_until(&mut w, 4).0.is_empty());
        replace(&cfg, "a: 1\n");
        assert_eq!(keys(&poll_until(&mut w, 4).0), [("n", Watched::Config)]);
    }

    #[test]
    fn a_file_missing_at_first_is_reported_when_it_appears() {
        let dir = TempDir::new("appears");
        let cfg = dir.path("cfg.yaml");
        let mut w = FileWatch::new();
        w.add("n", &cfg, Watched::Config);
        assert!(w.poll().is_empty());
        std::fs::write(&cfg, "a: 1\n").unwrap();
        assert!(w.poll().is_empty());
        assert_eq!(keys(&w.poll()), [("n", Watched::Config)]);
    }

    #[cfg(unix)]
    #[test]
    fn symbolic_links_are_followed() {
        let dir = TempDir::new("symlink");
        std::fs::write(dir.path("v1.yaml"), "a: 1\n").unwrap();
        std::fs::write(dir.path("v2.yaml"), "a: 2\n").unwrap();
        let link = dir.path("cfg.yaml");
        std::os::unix::fs::symlink(dir.path("v1.yaml"), &link).unwrap();
        let mut w = FileWatch::new();
        w.add("n", &link, Watched::Config);

        // The target changes in place.
        std::fs::write(dir.path("v1.yaml"), "a: 10\n").unwrap();
        assert_eq!(keys(&poll_until(&mut w, 4).0), [("n", Watched::Config)]);
        // The link is pointed at another file.
        std::fs::remove_file(&link).unwrap();
        std::os::unix::fs::symlink(dir.path("v2.yaml"), &link).unwrap();
        let (changes, _) = poll_until(&mut w, 4);
        assert_eq!(changes.len(), 1);
        assert_eq!(changes[0].path, link);
    }

    #[test]
    fn add_again_replaces_and_remove_forgets() {
        let dir = TempDir::new("add-remove");
        let cfg = dir.path("cfg.yaml");
        std::fs::write(&cfg, "a: 1\n").unwrap();
        let mut w = FileWatch::new();
        w.add("n", &cfg, Watched::Config);
        replace(&cfg, "a: 2\n");
        // Re-added after a reload: the new content is the baseline.
        w.add("n", &cfg, Watched::Config);
        assert_eq!(w.len(), 1);
        assert!(poll_until(&mut w, 4).0.is_empty());

        w.add("m", &cfg, Watched::Config);
        w.remove("n");
        assert_eq!(w.len(), 1);
        replace(&cfg, "a: 3\n");
        assert_eq!(keys(&poll_until(&mut w, 4).0), [("m", Watched::Config)]);
        w.remove("m");
        assert!(w.is_empty());
    }
}
