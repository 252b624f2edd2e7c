//! The progress bar of a training run (indicatif) and the log writer that keeps it whole.
//!
//! On a terminal the run's progress is one indicatif bar, redrawn in place; every log line goes
//! through [`LogWriter`], which prints it with the bar suspended, so a log line never lands in
//! the middle of the bar. [`progress_line`] lays the line out for the terminal's width: the
//! figures that do not fit are left out, least important first, so the bar stays one line. Off
//! a terminal the same line is printed every 10 s instead.

use std::io::Write;
use std::sync::OnceLock;

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

/// Every bar of this process draws through this (on stderr).
pub fn multi() -> &'static MultiProgress {
    static MULTI: OnceLock<MultiProgress> = OnceLock::new();
    MULTI.get_or_init(|| MultiProgress::with_draw_target(ProgressDrawTarget::stderr()))
}

/// stderr for log lines, with the progress bars hidden while a line is written (give
/// `tracing_subscriber::fmt().with_writer(LogWriter::default)`).
#[derive(Clone, Copy, Debug, Default)]
pub struct LogWriter;

impl Write for LogWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        multi().suspend(|| std::io::stderr().write_all(buf))?;
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

/// A bar for `budget` env steps drawn by [`multi`] (hidden where stderr is not a terminal).
pub fn bar(budget: u64) -> ProgressBar {
    let bar = ProgressBar::new(budget);
    // The line is laid out by `progress_line`, which knows what to drop at a given width.
    bar.set_style(
        ProgressStyle::with_template("{msg}").unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    multi().add(bar)
}

/// Width of the terminal on stderr, or 80.
pub fn term_width() -> usize {
    console::Term::stderr()
        .size_checked()
        .map_or(80, |(_, cols)| usize::from(cols))
}

/// What the progress line shows.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Progress {
    /// The run's name.
    pub name: String,
    /// Env steps so far and the budget.
    pub steps: u64,
    /// The run's budget in env steps.
    pub budget: u64,
    /// Updates so far.
    pub updates: u64,
    /// Training episodes so far.
    pub episodes: u64,
    /// Env steps per second in this session.
    pub rate: f64,
    /// Seconds left at that rate.
    pub eta_s: Option<f64>,
    /// Team return of the last training episode.
    pub last_return: Option<f64>,
    /// The last evaluation's mean team return.
    pub last_eval: Option<f64>,
    /// The best evaluation so far.
    pub best_eval: Option<f64>,
    /// ε of the acting policy now.
    pub epsilon: Option<f64>,
    /// The greedy action gap of the last window.
    pub gap: Option<f64>,
    /// Appended figures (cluster: lag, actors).
    pub extra: String,
}

/// Seconds as `h:mm:ss`.
pub fn hms(seconds: f64) -> String {
    let s = seconds.max(0.0).round() as u64;
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

/// The line for `width` columns: name, a bar and the percentage always; then, as room allows,
/// ETA, steps, evaluation and best, return, ε, steps/s, updates, episodes, gap, the extra
/// figures (in that order of importance). Never longer than `width` characters.
pub fn progress_line(p: &Progress, width: usize) -> String {
    let frac = if p.budget == 0 {
        0.0
    } else {
        (p.steps as f64 / p.budget as f64).clamp(0.0, 1.0)
    };
    let f2 = |x: Option<f64>| x.map_or("-".to_string(), |v| format!("{v:.2}"));
    let optional = [
        format!("ETA {}", p.eta_s.map_or("-".into(), hms)),
        format!("{}/{}", si(p.steps), si(p.budget)),
        format!("eval {} best {}", f2(p.last_eval), f2(p.best_eval)),
        format!("return {}", f2(p.last_return)),
        format!("ε {}", p.epsilon.map_or("-".into(), |e| format!("{e:.2}"))),
        format!("{:.0} steps/s", p.rate),
        format!("upd {}", p.updates),
        format!("ep {}", p.episodes),
        format!("gap {}", f2(p.gap)),
        p.extra.trim().trim_start_matches('|').trim().to_string(),
    ];
    let name: String = p
        .name
        .chars()
        .take(width.saturating_sub(14).max(1))
        .collect();
    let head = format!("{name} {:>3.0}%", 100.0 * frac);
    // The bar gets what is left after the fields that fit, between 10 and 30 columns.
    let mut tail = String::new();
    let len = |s: &str| s.chars().count();
    for f in optional.iter().filter(|f| !f.is_empty()) {
        let candidate = format!("{tail} | {f}");
        if len(&head) + 3 + 10 + len(&candidate) <= width {
            tail = candidate;
        } else {
            break;
        }
    }
    let room = width.saturating_sub(len(&head) + 3 + len(&tail));
    let bar_w = room.min(30);
    let line = if bar_w >= 4 {
        let filled = (frac * bar_w as f64).round() as usize;
        format!(
            "{head} [{}{}]{tail}",
            "=".repeat(filled),
            " ".repeat(bar_w - filled)
        )
    } else {
        format!("{head}{tail}")
    };
    line.chars().take(width).collect()
}

/// A count with a k/M suffix (`450k`, `1.2M`).
fn si(n: u64) -> String {
    match n {
        0..1_000 => n.to_string(),
        1_000..1_000_000 => format!("{}k", n / 1_000),
        _ => format!("{:.1}M", n as f64 / 1e6),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use indicatif::TermLike;

    fn sample() -> Progress {
        Progress {
            name: "switch".into(),
            steps: 225_000,
            budget: 450_000,
            updates: 4_480,
            episodes: 903,
            rate: 151.4,
            eta_s: Some(1486.0),
            last_return: Some(38.1),
            last_eval: Some(36.2),
            best_eval: Some(38.97),
            epsilon: Some(0.0),
            gap: Some(0.12),
            extra: " | lag 1.2 upd | actors 2".into(),
        }
    }

    #[test]
    fn eta_reads_as_hours_minutes_seconds() {
        assert_eq!(hms(1486.0), "0:24:46");
        assert_eq!(hms(3.0 * 3600.0 + 61.0), "3:01:01");
        assert_eq!(hms(-5.0), "0:00:00");
    }

    #[test]
    fn the_line_fits_every_width_and_keeps_the_most_important_figures() {
        for width in [20, 40, 60, 80, 100, 120, 200] {
            let line = progress_line(&sample(), width);
            assert!(line.chars().count() <= width, "{width}: {line:?}");
            assert!(!line.contains('\n'));
            assert!(line.starts_with("switch  50%"), "{line}");
        }
        let at80 = progress_line(&sample(), 80);
        assert!(at80.contains("ETA 0:24:46"), "{at80}");
        assert!(at80.contains("eval 36.20 best 38.97"), "{at80}");
        assert!(at80.contains('['), "a bar at 80 columns: {at80}");
        let wide = progress_line(&sample(), 200);
        assert!(
            wide.contains("ε 0.00") && wide.contains("actors 2"),
            "{wide}"
        );
    }

    #[test]
    fn log_lines_printed_while_the_bar_shows_never_tear_it() {
        let term = indicatif::InMemoryTerm::new(12, 80);
        let multi =
            MultiProgress::with_draw_target(ProgressDrawTarget::term_like(Box::new(term.clone())));
        let bar = multi.add(ProgressBar::new(100));
        bar.set_style(ProgressStyle::with_template("{msg}").unwrap());
        for i in 0..5 {
            bar.set_message(progress_line(&sample(), 80));
            // What `LogWriter` does with stderr: write the line with the bars suspended.
            multi
                .suspend(|| term.write_line(&format!("INFO evaluation {i} team_return=38.9")))
                .unwrap();
        }
        // A final forced draw (set_message alone is rate-limited).
        bar.abandon_with_message(progress_line(&sample(), 80));
        let screen = term.contents();
        let lines: Vec<&str> = screen.lines().filter(|l| !l.trim().is_empty()).collect();
        assert_eq!(lines.len(), 6, "five log lines and one bar line:\n{screen}");
        for (i, l) in lines[..5].iter().enumerate() {
            assert_eq!(
                l.trim_end(),
                format!("INFO evaluation {i} team_return=38.9")
            );
        }
        assert!(lines[5].starts_with("switch  50%"), "{screen}");
        assert!(lines.iter().all(|l| l.chars().count() <= 80));
    }
}
