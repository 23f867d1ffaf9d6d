//! Progress display and the report every command prints: human-readable on stdout by default,
//! one JSON object with `--json`.

use std::io::Write;
use std::time::Duration;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressState, ProgressStyle};
use p2v_core::{StageTime, Stages};
use serde_json::{Map, Value, json};

use crate::Global;

/// A spinner on stderr naming the running stage; hidden with `--quiet`, `--json`, or when
/// stderr is not a terminal.
pub struct Progress {
    bar: ProgressBar,
}

impl Progress {
    /// A spinner for a command titled `title`.
    pub fn new(global: &Global, title: &str) -> Progress {
        let bar = if global.quiet || global.json {
            ProgressBar::hidden()
        } else {
            ProgressBar::new_spinner()
        };
        bar.set_style(
            ProgressStyle::with_template("{spinner} {prefix} {msg} [{elapsed}]")
                .unwrap_or_else(|_| ProgressStyle::default_spinner()),
        );
        bar.set_prefix(title.to_string());
        bar.enable_steady_tick(Duration::from_millis(100));
        Progress { bar }
    }

    /// A stage runner that shows each stage's name as it starts.
    pub fn stages(&self) -> Stages<'_> {
        Stages::with_observer(move |stage| self.bar.set_message(stage))
    }

    /// A bar over `len` items on stderr with the rate and the time left, for a command titled
    /// `title`; hidden as [`Progress::new`] is.
    pub fn counter(global: &Global, title: &str, len: usize) -> Progress {
        let bar = if global.quiet || global.json {
            ProgressBar::hidden()
        } else {
            ProgressBar::new(len as u64)
        };
        bar.set_style(
            ProgressStyle::with_template(
                "{prefix} [{bar:30}] {pos}/{len} {per_minute} ETA {eta} {msg}",
            )
            .map(|s| {
                s.with_key("per_minute", |state: &ProgressState, w: &mut dyn std::fmt::Write| {
                    let _ = write!(w, "{:.1} files/min", 60.0 * state.per_sec());
                })
                .progress_chars("=> ")
            })
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        bar.set_prefix(title.to_string());
        bar.enable_steady_tick(Duration::from_millis(500));
        Progress { bar }
    }

    /// Counts one item done, with `message` shown after the bar.
    pub fn advance(&self, message: String) {
        self.bar.inc(1);
        self.bar.set_message(message);
    }

    /// Prints `note` as one line on stderr above the progress display (not with `--quiet`).
    pub fn note(&self, global: &Global, note: &str) {
        if !global.quiet {
            self.bar.suspend(|| eprintln!("note: {note}"));
        }
    }

    /// Prints `warning` as one `warning:` line on stderr above the progress display (also
    /// with `--quiet`: it is about the input, not the progress).
    pub fn warn(&self, warning: &str) {
        self.bar.suspend(|| eprintln!("warning: {warning}"));
    }

    /// Removes the spinner.
    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}

/// An ordered report: sections of key/value pairs, printed as text or JSON.
#[derive(Default)]
pub struct Report {
    root: Map<String, Value>,
}

impl Report {
    /// Adds a top-level entry.
    pub fn set(&mut self, key: &str, value: impl serde::Serialize) {
        self.root.insert(key.to_string(), serde_json::to_value(value).unwrap_or(Value::Null));
    }

    /// Adds the stage times as `timings` (seconds) with their total.
    pub fn timings(&mut self, key: &str, times: &[StageTime]) {
        let mut m = Map::new();
        for t in times {
            let entry = m.entry(t.stage.to_string()).or_insert(json!(0.0));
            *entry = json!(entry.as_f64().unwrap_or(0.0) + t.seconds);
        }
        m.insert("total".into(), json!(times.iter().map(|t| t.seconds).sum::<f64>()));
        self.root.insert(key.to_string(), Value::Object(m));
    }

    /// Prints the report on stdout. A stdout that cannot take it (a closed pipe, a full disk)
    /// is an error of the command, not a panic of `println!`.
    pub fn print(&self, global: &Global) -> anyhow::Result<()> {
        let out = if global.json {
            format!("{}\n", Value::Object(self.root.clone()))
        } else {
            let mut out = String::new();
            write_text(&mut out, &self.root, 0, false);
            out
        };
        let mut stdout = std::io::stdout().lock();
        stdout
            .write_all(out.as_bytes())
            .and_then(|()| stdout.flush())
            .context("cannot write the report to standard output")
    }
}

fn write_text(out: &mut String, map: &Map<String, Value>, depth: usize, seconds: bool) {
    let pad = "  ".repeat(depth);
    let width = map.keys().map(String::len).max().unwrap_or(0);
    for (k, v) in map {
        match v {
            Value::Object(inner) => {
                out.push_str(&format!("{pad}{k}:\n"));
                write_text(out, inner, depth + 1, k.ends_with("timings"));
            }
            _ => out.push_str(&format!("{pad}{k:<width$}  {}\n", scalar(v, seconds))),
        }
    }
}

fn scalar(v: &Value, seconds: bool) -> String {
    match v {
        Value::Number(n) if seconds => format!("{:.3} s", n.as_f64().unwrap_or(0.0)),
        Value::Number(n) if n.is_f64() => {
            let x = n.as_f64().unwrap_or(0.0);
            if x != 0.0 && (x.abs() < 1e-3 || x.abs() >= 1e6) {
                format!("{x:.4e}")
            } else {
                format!("{x:.6}")
            }
        }
        Value::String(s) => s.clone(),
        Value::Array(items) => {
            items.iter().map(|i| scalar(i, false)).collect::<Vec<_>>().join(", ")
        }
        other => other.to_string(),
    }
}
