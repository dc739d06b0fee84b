//! Progress for people and for logs. In a terminal, an indicatif bar; elsewhere (CI, `nohup`,
//! a log file) indicatif draws nothing, so a 15-minute run would be silent: there a log line
//! goes out at a steady interval instead, with the position, the rate, the ETA and the
//! caller's message (losses, running success).

use std::io::IsTerminal;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};

/// How often a log line goes out when standard error is not a terminal.
pub const LOG_INTERVAL: Duration = Duration::from_secs(10);

pub struct Progress {
    bar: ProgressBar,
    label: String,
    /// `Some(interval)` when progress goes to the log instead of a bar.
    log_every: Option<Duration>,
    state: Mutex<State>,
}

struct State {
    start: Instant,
    last_line: Instant,
    /// Where this session started (a resumed run's step): the rate counts what it did.
    first: u64,
    position: u64,
    message: String,
}

impl Progress {
    /// A bar on a terminal, log lines every [`LOG_INTERVAL`] elsewhere.
    pub fn new(len: u64, label: &str) -> Progress {
        Progress::starting_at(len, label, 0)
    }

    /// As [`Progress::new`], for work of which `first` units were done before (a resumed run):
    /// the rate and the ETA count only what this session does.
    pub fn starting_at(len: u64, label: &str, first: u64) -> Progress {
        let log_every = (!std::io::stderr().is_terminal()).then_some(LOG_INTERVAL);
        Progress::with(len, label, log_every, first)
    }

    fn with(len: u64, label: &str, log_every: Option<Duration>, first: u64) -> Progress {
        let bar = if log_every.is_some() {
            ProgressBar::hidden()
        } else {
            ProgressBar::new(len)
        };
        bar.set_length(len);
        bar.set_style(
            ProgressStyle::with_template("{prefix:>10} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta} {msg}")
                .expect("a valid template")
                .progress_chars("=> "),
        );
        bar.set_prefix(label.to_string());
        bar.set_position(first);
        bar.reset_eta();
        let now = Instant::now();
        Progress {
            bar,
            label: label.to_string(),
            log_every,
            state: Mutex::new(State {
                start: now,
                last_line: now,
                first,
                position: first,
                message: String::new(),
            }),
        }
    }

    pub fn set_position(&self, position: u64) {
        self.bar.set_position(position);
        self.update(|s| s.position = position);
    }

    pub fn inc(&self, n: u64) {
        self.bar.inc(n);
        self.update(|s| s.position += n);
    }

    pub fn set_message(&self, message: String) {
        self.update(|s| s.message = message.clone());
        self.bar.set_message(message);
    }

    /// Clears the bar; in a log, one last line with the totals.
    pub fn finish_and_clear(&self) {
        self.bar.finish_and_clear();
        if self.log_every.is_some() {
            let s = self.state.lock().expect("progress state");
            tracing::info!("{}", self.line(&s, Instant::now()));
        }
    }

    fn update(&self, f: impl FnOnce(&mut State)) {
        let mut s = self.state.lock().expect("progress state");
        f(&mut s);
        if let Some(line) = self.due(&mut s, Instant::now()) {
            tracing::info!("{line}");
        }
    }

    /// The log line to write at `now`, if one is due.
    fn due(&self, s: &mut State, now: Instant) -> Option<String> {
        let every = self.log_every?;
        if now.duration_since(s.last_line) < every {
            return None;
        }
        s.last_line = now;
        Some(self.line(s, now))
    }

    fn line(&self, s: &State, now: Instant) -> String {
        let len = self.bar.length().unwrap_or(0);
        let elapsed = now.duration_since(s.start).as_secs_f64();
        let rate = s.position.saturating_sub(s.first) as f64 / elapsed.max(1e-9);
        let eta = if rate > 0.0 {
            len.saturating_sub(s.position) as f64 / rate
        } else {
            f64::NAN
        };
        let pct = 100.0 * s.position as f64 / len.max(1) as f64;
        let mut line = format!(
            "{}: {}/{len} ({pct:.0} %), {rate:.2}/s, elapsed {}, eta {}",
            self.label,
            s.position,
            clock(elapsed),
            clock(eta)
        );
        if !s.message.is_empty() {
            line.push_str(", ");
            line.push_str(&s.message);
        }
        line
    }
}

/// `h:mm:ss`, or `?` when unknown.
fn clock(seconds: f64) -> String {
    if !seconds.is_finite() {
        return "?".into();
    }
    let t = seconds.round() as u64;
    format!("{}:{:02}:{:02}", t / 3600, t / 60 % 60, t % 60)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_lines_come_at_the_interval_with_rate_eta_and_message() {
        let p = Progress::with(200, "train", Some(Duration::from_secs(10)), 0);
        let mut s = p.state.lock().unwrap();
        let t0 = s.start;
        s.position = 50;
        s.message = "loss 1.2345 success 40%".into();
        assert_eq!(p.due(&mut s, t0 + Duration::from_secs(5)), None, "not yet");
        let line = p.due(&mut s, t0 + Duration::from_secs(25)).expect("due after 10 s");
        assert_eq!(
            line,
            "train: 50/200 (25 %), 2.00/s, elapsed 0:00:25, eta 0:01:15, loss 1.2345 success 40%"
        );
        assert_eq!(
            p.due(&mut s, t0 + Duration::from_secs(30)),
            None,
            "the next one 10 s later"
        );
        assert!(p.due(&mut s, t0 + Duration::from_secs(36)).is_some());
        // A terminal gets the bar and no lines.
        // A resumed run: 100 steps done before, 20 in the 10 s of this session.
        let resumed = Progress::with(200, "train", Some(Duration::from_secs(10)), 100);
        let mut r = resumed.state.lock().unwrap();
        let t0 = r.start;
        r.position = 120;
        assert_eq!(
            resumed.due(&mut r, t0 + Duration::from_secs(10)).unwrap(),
            "train: 120/200 (60 %), 2.00/s, elapsed 0:00:10, eta 0:00:40"
        );
        let bar = Progress::with(10, "val", None, 0);
        let mut s = bar.state.lock().unwrap();
        let t0 = s.start;
        assert_eq!(bar.due(&mut s, t0 + Duration::from_secs(3600)), None);
        assert_eq!(clock(f64::NAN), "?");
        assert_eq!(clock(3725.0), "1:02:05");
    }
}
