//! A process's event log in its run folder (`<process>-events.log`): one line per event,
//! `<seconds on the monotonic clock> <text>`, flushed as written. The monotonic clock is
//! the one all processes of a machine share, so the supervisor's report can merge every
//! process's events into one timeline. Written by a process's main thread only, never by
//! a real-time loop; a loop's events carry the time they happened (`say_at`).

use std::fs::File;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use crate::clock::monotonic_ns;

/// The file name of `process`'s event log in its run folder.
pub fn event_log_name(process: &str) -> String {
    format!("{process}-events.log")
}

pub struct EventFile {
    file: Option<(PathBuf, File)>,
}

impl EventFile {
    /// `<run_dir>/<process>-events.log` (created or truncated); without a run folder the
    /// events only go to the process's own log.
    pub fn create(run_dir: Option<&Path>, process: &str) -> std::io::Result<Self> {
        let file = match run_dir {
            Some(dir) => {
                let path = dir.join(event_log_name(process));
                let file = File::create(&path).map_err(|e| {
                    std::io::Error::new(e.kind(), format!("creating {}: {e}", path.display()))
                })?;
                Some((path, file))
            }
            None => None,
        };
        Ok(Self { file })
    }

    pub fn path(&self) -> Option<&Path> {
        self.file.as_ref().map(|(p, _)| p.as_path())
    }

    /// Appends one event stamped now. A write error is not worth stopping a controller
    /// for: the line still reaches the process's log.
    pub fn say(&mut self, line: &str) {
        self.say_at(monotonic_ns(), line);
    }

    /// Appends one event stamped `monotonic_ns`: when it happened on a real-time loop,
    /// which is earlier than when its main thread gets to write it.
    pub fn say_at(&mut self, monotonic_ns: u64, line: &str) {
        if let Some((_, f)) = &mut self.file {
            let _ = writeln!(f, "{:.6} {line}", monotonic_ns as f64 * 1e-9);
        }
    }
}

/// One line of an event log: (monotonic seconds, text); `None` for a line that is not one.
pub fn parse_event_line(line: &str) -> Option<(f64, &str)> {
    let (t, text) = line.split_once(' ')?;
    let t: f64 = t.parse().ok()?;
    t.is_finite().then_some((t, text))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_round_trip() {
        let dir = std::env::temp_dir().join(format!("vocam-events-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let before = monotonic_ns() as f64 * 1e-9;
        let mut events = EventFile::create(Some(&dir), "test").unwrap();
        events.say("brakes engaged at step 3");
        let text = std::fs::read_to_string(events.path().unwrap()).unwrap();
        let (t, line) = parse_event_line(text.lines().next().unwrap()).unwrap();
        assert_eq!(line, "brakes engaged at step 3");
        assert!(t >= before - 1e-6 && t <= monotonic_ns() as f64 * 1e-9);
        assert!(parse_event_line("not an event").is_none());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
