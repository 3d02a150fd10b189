//! view binary: serves the live view of a stack on 127.0.0.1:PORT until SIGINT/SIGTERM
//! ([`view::process::run`]).

use std::path::PathBuf;

use clap::Parser;
use realtime::cli::{IgnoredLoopArgs, StackArgs};
use view::process::{ViewOptions, run};

#[derive(Parser)]
#[command(about = "The live view of the vocam stack: a page on 127.0.0.1 fed over a WebSocket")]
struct Args {
    #[command(flatten)]
    stack: StackArgs,
    /// It runs at normal priority wherever the kernel puts it.
    #[command(flatten)]
    _placement: IgnoredLoopArgs,
    /// TCP port on 127.0.0.1 (0: any free one, written to view.json in --run-dir).
    #[arg(long, default_value_t = 8765)]
    port: u16,
    /// Samples a second sent to the page.
    #[arg(long, default_value_t = 30.0)]
    rate_hz: f64,
    /// The page's files.
    #[arg(long, default_value = "tools/view/web")]
    web: PathBuf,
    /// The npm packages (three, urdf-loader) tools/setup installs.
    #[arg(long, default_value = ".deps/npm/node_modules")]
    node_modules: PathBuf,
    #[arg(long, default_value = "assets/iiwa14.urdf")]
    urdf: PathBuf,
}

fn main() -> std::process::ExitCode {
    realtime::cli::main_of("view", || {
        let args = Args::parse();
        args.stack.create_run_dir()?;
        run(ViewOptions {
            names: args.stack.names(),
            port: args.port,
            rate_hz: args.rate_hz,
            web: args.web,
            node_modules: args.node_modules,
            urdf: args.urdf,
            run_dir: args.stack.run_dir,
        })
    })
}
