//! bench: the benchmarks behind BENCHMARKS.md, each beside a reference measured in the same
//! run, and the stand-ins they need (the IPC peer process, the load, hand-given plans).
//!
//! - [`model`]: `vocam bench model`, robot-model against MuJoCo's routines.
//! - [`ipc`]: `vocam bench ipc` and its peer process: schema messages against raw iceoryx2.
//! - [`render`]: `vocam bench render`, the camera's ray cast per frame.
//! - [`jitter`]: `vocam bench jitter`, the controller's lateness against the machine's
//!   floor, idle and loaded; the stack and load processes it starts.
//! - [`sync`]: `vocam bench sync`, the controller's cycle against the plant's step, per
//!   cycle trigger (each state, or its own clock).
//! - [`qp`]: `vocam bench qp`, clarabel against the condensed solver, and the backward pass.
//! - [`qpnet`]: `vocam bench qpnet`, QPNet inference per kernel, warm, cold and warmed.
//! - [`planner`]: `vocam bench planner`, the planner live per task, woken by its
//!   measurements, on every one and on its own clock, with sensor to torque.
//! - [`planner_rows`]: `vocam bench planner --offline`, the planner's step with the hard
//!   Cartesian rows against the same step without them, on closed-loop states.
//! - [`link`]: `vocam bench link`, the planner across the Zenoh link against the local one.
//! - [`conv`]: `vocam bench conv`, the encoder's training convolutions, candle's against
//!   the perception kernels' custom op, forward and backward, and a training epoch with each.
//! - [`encoder`]: `vocam bench encoder`, the perception encoder per frame against candle,
//!   and its accuracy on images it was not trained on.
//! - [`hand_plan`]: `vocam hand-plan`, swing plans in place of the planner.

pub mod conv;
pub mod encoder;
pub mod hand_plan;
pub mod ipc;
pub mod jitter;
pub mod link;
pub mod model;
pub mod planner;
pub mod planner_rows;
pub mod qp;
pub mod qpnet;
pub mod render;
pub mod sync;

/// `vocam bench ...`: benchmarks (figures for BENCHMARKS.md).
#[derive(Debug, clap::Subcommand)]
pub enum BenchCommand {
    Model(model::ModelBenchArgs),
    Ipc(ipc::IpcBenchArgs),
    Planner(planner::PlannerBenchArgs),
    #[command(hide = true)]
    IpcPeer(ipc::IpcPeerArgs),
    Jitter(jitter::JitterBenchArgs),
    #[command(hide = true)]
    Burn(jitter::BurnArgs),
    Qp(qp::QpBenchArgs),
    Qpnet(qpnet::QpNetBenchArgs),
    Render(render::RenderBenchArgs),
    Sync(sync::SyncBenchArgs),
    Encoder(encoder::EncoderBenchArgs),
    Conv(conv::ConvBenchArgs),
    Link(link::LinkBenchArgs),
}

impl BenchCommand {
    pub fn run(self) -> anyhow::Result<()> {
        match self {
            BenchCommand::Model(a) => a.run(),
            BenchCommand::Ipc(a) => a.run(),
            BenchCommand::Planner(a) => a.run(),
            BenchCommand::IpcPeer(a) => a.run(),
            BenchCommand::Jitter(a) => a.run(),
            BenchCommand::Burn(a) => a.run(),
            BenchCommand::Qp(a) => a.run(),
            BenchCommand::Qpnet(a) => a.run(),
            BenchCommand::Render(a) => a.run(),
            BenchCommand::Sync(a) => a.run(),
            BenchCommand::Encoder(a) => a.run(),
            BenchCommand::Conv(a) => a.run(),
            BenchCommand::Link(a) => a.run(),
        }
    }
}
