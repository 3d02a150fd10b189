//! tools: the `vocam` command line (model inspection, data generation, training, offline
//! evaluation, benchmarks, the stack supervisor), as a library so tests can call it.

pub mod bench_ipc;
pub mod bench_jitter;
pub mod bench_model;
pub mod bench_planner;
pub mod bench_qp;
pub mod bench_render;
pub mod datagen;
pub mod eval_offline;
pub mod hand_plan;
pub mod model_report;
pub mod observer;
pub mod run_report;
pub mod snapshot;
pub mod soak;
pub mod supervisor;
pub mod svg;
pub mod timeline;

pub use realtime::report::write_atomically;
