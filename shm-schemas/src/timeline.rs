//! Where a round trip's microseconds go: wall-clock marks at each hop of a step, recorded by
//! the client and the service in their own processes and merged afterwards by step index
//! (`tools/timeline.py`). A per-stage timing from inside the service cannot see the hops
//! between the processes (a wake-up, a notification, a loan), which are most of the overhead
//! beside a model step on a small VM.
//!
//! Off unless built with the `timeline` feature (`cargo build --release --features
//! samtm-shm-schemas/timeline`): without it `mark` is empty and inlined away. With it, a
//! process records into memory reserved at its first mark (a mark costs a clock read and an
//! uncontended lock, about 50 ns), and `dump` writes the marks to `$SAMTM_TIMELINE/<pid>.tsv`
//! when that variable names a folder; the client dumps when it is dropped, the service when it
//! stops. The clock is `CLOCK_REALTIME` (`SystemTime`), the one clock both processes read alike.

/// A hop of a step. The numbers are the file's first column.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Mark {
    /// Client: the request is written, about to be sent.
    ClientSend = 0,
    /// Client: the request is sent (before the service is notified).
    ClientSent = 1,
    /// Client: the service is notified; the wait starts.
    ClientNotified = 2,
    /// Service: its wait for requests ended on a notification.
    ServiceWoken = 3,
    /// Service: the request is taken from the queue.
    ServiceReceived = 4,
    /// Service: the model's batch came back.
    ModelDone = 5,
    /// Service: the response is loaned.
    ServiceLoaned = 6,
    /// Service: the response is sent (before the client is notified).
    ServiceSent = 7,
    /// Service: the client is notified.
    ServiceNotified = 8,
    /// Client: its wait on the response event returned.
    ClientWoken = 9,
    /// Client: the response is taken.
    ClientReceived = 10,
    /// Client: the response is decoded; the step returns.
    ClientDone = 11,
}

#[cfg(feature = "timeline")]
mod record {
    use super::Mark;
    use std::sync::Mutex;
    use std::time::{SystemTime, UNIX_EPOCH};

    /// Marks reserved at once, so that recording never allocates while serving.
    const RESERVED: usize = 1 << 18;

    static MARKS: Mutex<Vec<(u8, u64, u64)>> = Mutex::new(Vec::new());

    pub fn mark(mark: Mark, step: u64) {
        let ns = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        if let Ok(mut marks) = MARKS.lock() {
            if marks.capacity() == 0 {
                marks.reserve(RESERVED);
            }
            if marks.len() < RESERVED {
                marks.push((mark as u8, step, ns));
            }
        }
    }

    pub fn dump() -> std::io::Result<()> {
        use std::io::Write;
        let Some(dir) = std::env::var_os("SAMTM_TIMELINE") else {
            return Ok(());
        };
        let marks = match MARKS.lock() {
            Ok(mut m) => std::mem::take(&mut *m),
            Err(_) => return Ok(()),
        };
        if marks.is_empty() {
            return Ok(());
        }
        std::fs::create_dir_all(&dir)?;
        let path = std::path::Path::new(&dir).join(format!("{}.tsv", std::process::id()));
        let mut out = std::io::BufWriter::new(
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(path)?,
        );
        for (mark, step, ns) in marks {
            writeln!(out, "{mark}\t{step}\t{ns}")?;
        }
        out.flush()
    }
}

/// Records `mark` for step `step` (nothing without the `timeline` feature).
#[inline(always)]
pub fn mark(mark: Mark, step: u64) {
    #[cfg(feature = "timeline")]
    record::mark(mark, step);
    #[cfg(not(feature = "timeline"))]
    let _ = (mark, step);
}

/// Records `mark` for a request that is a step's (`Some(index)`); nothing for the others
/// (health, end-session), which have no step index to merge by.
#[inline(always)]
pub fn mark_step(step: Option<u64>, mark: Mark) {
    if let Some(step) = step {
        self::mark(mark, step);
    }
}

/// Appends this process's marks to `$SAMTM_TIMELINE/<pid>.tsv` and forgets them (nothing
/// without the feature or the variable).
pub fn dump() -> std::io::Result<()> {
    #[cfg(feature = "timeline")]
    return record::dump();
    #[cfg(not(feature = "timeline"))]
    Ok(())
}

#[cfg(all(test, feature = "timeline"))]
mod tests {
    use super::*;

    #[test]
    fn marks_reach_the_file_in_order() {
        let dir = std::env::temp_dir().join(format!("samtm-timeline-{}", std::process::id()));
        std::env::set_var("SAMTM_TIMELINE", &dir);
        mark(Mark::ClientSend, 7);
        mark(Mark::ClientDone, 7);
        dump().unwrap();
        let text =
            std::fs::read_to_string(dir.join(format!("{}.tsv", std::process::id()))).unwrap();
        let rows: Vec<Vec<u64>> = text
            .lines()
            .map(|l| l.split('\t').map(|v| v.parse().unwrap()).collect())
            .collect();
        assert_eq!(rows.len(), 2);
        assert_eq!((rows[0][0], rows[0][1]), (0, 7));
        assert_eq!((rows[1][0], rows[1][1]), (11, 7));
        assert!(rows[1][2] >= rows[0][2]);
        std::fs::remove_dir_all(dir).unwrap();
    }
}
