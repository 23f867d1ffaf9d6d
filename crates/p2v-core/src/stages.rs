//! Runs the named stages of a pipeline, times them and tells a progress display when each
//! one starts. Cost: one clock read per stage.

use std::time::Instant;

use serde::Serialize;

/// Wall-clock time of one stage.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StageTime {
    /// Stage name.
    pub stage: &'static str,
    /// Seconds.
    pub seconds: f64,
}

/// Runs stages, records their times and tells an optional observer (a progress display) when
/// each one starts.
#[derive(Default)]
pub struct Stages<'a> {
    /// Times of the stages run so far, in order.
    pub times: Vec<StageTime>,
    observer: Option<Box<dyn FnMut(&'static str) + 'a>>,
}

impl<'a> Stages<'a> {
    /// Stages reported to `observer` as they start.
    pub fn with_observer(observer: impl FnMut(&'static str) + 'a) -> Self {
        Stages { times: Vec::new(), observer: Some(Box::new(observer)) }
    }

    /// Runs `f` as stage `stage`; a stage run again right after itself (in steps) is timed
    /// as one.
    pub fn run<T>(&mut self, stage: &'static str, f: impl FnOnce() -> T) -> T {
        let again = self.times.last().is_some_and(|last| last.stage == stage);
        if let (Some(o), false) = (self.observer.as_mut(), again) {
            o(stage);
        }
        let t = Instant::now();
        let out = f();
        let seconds = t.elapsed().as_secs_f64();
        match self.times.last_mut() {
            Some(last) if again => last.seconds += seconds,
            _ => self.times.push(StageTime { stage, seconds }),
        }
        out
    }

    /// Sum of all stage times.
    pub fn total_seconds(&self) -> f64 {
        self.times.iter().map(|s| s.seconds).sum()
    }
}
