//! The control loop: newest frame -> policy -> safe action -> sink, on a deadline.
//!
//! Each step has a deadline one period (1 / control rate) after it started; a step that
//! emits its action after the deadline is an overrun, counted, and the schedule restarts
//! from now (no burst of catch-up steps). A failing source is retried `retries` times if
//! it is live (a camera); then, as for any other source or inference failure, the safe
//! action is sent once and the run ends with an error.

use std::time::{Duration, Instant};

use serde::Serialize;

use crate::action::ActionMapper;
use crate::frame::Frame;
use crate::policy::{Policy, PolicyError};
use crate::sink::{ActionRecord, ActionSink};
use crate::source::{FrameSource, SourceError};

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("source failed after {attempts} attempts: {source}")]
    Source { attempts: u32, source: SourceError },
    #[error("policy step {step}: {source}")]
    Policy { step: u64, source: PolicyError },
    #[error("action sink failed: {0}")]
    Sink(std::io::Error),
}

#[derive(Clone, Debug)]
pub struct LoopOptions {
    /// Steps per second; `None` = as fast as frames come (no deadline).
    pub rate_hz: Option<f64>,
    pub max_steps: Option<u64>,
    /// Retries of a failing live source before giving up.
    pub retries: u32,
    pub retry_delay: Duration,
}

#[derive(Debug, Default, Clone, Serialize)]
pub struct Summary {
    pub steps: u64,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    pub overruns: u64,
    pub nonfinite_events: u64,
    pub safe_actions: u64,
    pub dropped_frames: u64,
    pub source_retries: u64,
    pub error: Option<String>,
}

pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let rank = (p / 100.0 * (sorted.len() - 1) as f64).round() as usize;
    sorted[rank.min(sorted.len() - 1)]
}

pub fn run(
    policy: &mut Policy,
    source: &mut dyn FrameSource,
    sink: &mut dyn ActionSink,
    mapper: &mut ActionMapper,
    o: &LoopOptions,
) -> (Summary, Result<(), RunError>) {
    let start = Instant::now();
    let img = policy.manifest().image.clone();
    let period = o.rate_hz.filter(|r| *r > 0.0).map(|r| Duration::from_secs_f64(1.0 / r));
    let mut latencies: Vec<f64> = Vec::with_capacity(o.max_steps.unwrap_or(4096).min(1 << 20) as usize);
    let mut s = Summary::default();
    let mut step: u64 = 0;
    let mut tick = Instant::now();
    let result = loop {
        if o.max_steps.is_some_and(|m| step >= m) {
            break Ok(());
        }
        let frame = match next_frame(source, o, &mut s) {
            Ok(Some(f)) => f,
            Ok(None) => break Ok(()),
            Err(e) => {
                let safe = mapper.safe_action();
                let _ = sink.emit(&ActionRecord {
                    step,
                    t: start.elapsed().as_secs_f64(),
                    action: &safe,
                    latency_ms: 0.0,
                    safe: true,
                });
                s.safe_actions += 1;
                break Err(e);
            }
        };
        let frame = frame.resized(img.width, img.height);
        let t0 = Instant::now();
        let out = policy.step(&frame);
        let latency = t0.elapsed().as_secs_f64() * 1e3;
        let (action, safe) = mapper.map(out.as_ref().ok());
        s.safe_actions += safe as u64;
        let rec = ActionRecord {
            step,
            t: start.elapsed().as_secs_f64(),
            action,
            latency_ms: latency,
            safe,
        };
        if let Err(e) = sink.emit(&rec) {
            break Err(RunError::Sink(e));
        }
        latencies.push(latency);
        if let Err(e) = out {
            break Err(RunError::Policy { step, source: e });
        }
        step += 1;
        if let Some(p) = period {
            let deadline = tick + p;
            let now = Instant::now();
            if now > deadline {
                s.overruns += 1;
                tick = now;
            } else {
                std::thread::sleep(deadline - now);
                tick = deadline;
            }
        }
    };
    s.steps = step;
    s.nonfinite_events = mapper.nonfinite_events;
    s.dropped_frames = source.dropped();
    latencies.sort_by(|a, b| a.total_cmp(b));
    s.p50_ms = percentile(&latencies, 50.0);
    s.p99_ms = percentile(&latencies, 99.0);
    s.max_ms = latencies.last().copied().unwrap_or(0.0);
    if let Err(e) = &result {
        s.error = Some(e.to_string());
    }
    (s, result)
}

/// The next frame, retrying a failing live source up to `o.retries` times.
fn next_frame(source: &mut dyn FrameSource, o: &LoopOptions, s: &mut Summary) -> Result<Option<Frame>, RunError> {
    let mut attempts = 0;
    loop {
        match source.next() {
            Ok(f) => return Ok(f),
            Err(e) => {
                attempts += 1;
                if source.is_live() && attempts <= o.retries {
                    s.source_retries += 1;
                    std::thread::sleep(o.retry_delay);
                    continue;
                }
                return Err(RunError::Source { attempts, source: e });
            }
        }
    }
}
