//! report: the report of a supervised run, from the files its processes and the supervisor
//! left in the run folder: interval logs, event logs, the observer's outcome. Markdown,
//! JSON, HTML and SVG plots. It reads files only: no iceoryx2, no MuJoCo.
//!
//! - [`intervals`]: the processes' HdrHistogram interval logs, per interval and in total.
//! - [`outcome`]: the run observer's files (`outcome.json`, `tracking.csv`) and their tables.
//! - [`timeline`]: `run.json` and every event log merged on one clock; the plot markers.
//! - [`run`]: the run report (`vocam report`): tables, verdicts against the budgets, plots.
//! - [`svg`]: the frame every plot shares, and the latency-distribution plot.
//! - [`summaries`]: the processes' exit summaries, typed.
//! - [`cli`]: `vocam report`, and helpers every command-line crate shares.

pub mod cli;
pub mod intervals;
pub mod outcome;
pub mod run;
pub mod summaries;
pub mod svg;
pub mod timeline;
