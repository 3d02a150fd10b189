//! `vocam bench qpnet`: QPNet inference on one core, per compiled kernel (the baseline
//! x86-64 one and AVX2, which give the same bits) and per cache state, to find why the
//! network is slower live at 50 Hz than back to back:
//! - warm: straight after the previous inference (the weights in the cache);
//! - cold: after streaming a buffer larger than the last-level cache through the core (the
//!   weights from memory, as after 20 ms of other work);
//! - warmed: cold, then [`QpNet::warm`] (what the planner does on the measurement before a
//!   planned one), then the inference.
//!
//! The same for the weights rounded to bfloat16 (half the bytes; not used by the planner),
//! with the largest change it makes to an output.
//!
//! The cases take turns on each input, so the machine's noise hits them alike.
//! Reported: p50, p99, p99.9, max per case, and the ratio of each p50 to the warm AVX2 one.

use std::hint::black_box;
use std::path::PathBuf;

use indicatif::{ProgressBar, ProgressStyle};
use planner::qpnet::QpNet;
use realtime::clock::monotonic_ns;
use realtime::{Percentiles, percentiles};
use serde::Serialize;

/// Bytes streamed to push the weights out of every cache (the L3 is 32 MiB here).
const EVICT_BYTES: usize = 96 << 20;

#[derive(Debug, Serialize)]
pub struct QpNetBenchRow {
    pub kernel: &'static str,
    pub cache: &'static str,
    pub inference_ns: Percentiles,
}

/// QPNet inference per compiled kernel and cache state.
#[derive(Debug, clap::Args)]
pub struct QpNetBenchArgs {
    /// Inferences per case.
    #[arg(long, default_value_t = 1000)]
    samples: usize,
    #[arg(long, default_value = "models/qpnet-reach.safetensors")]
    model: PathBuf,
    #[arg(long, default_value = "assets/planner.toml")]
    config: PathBuf,
    /// Pin the bench to this CPU.
    #[arg(long, default_value_t = 0)]
    cpu: usize,
    #[arg(long, default_value = "runs/bench-qpnet")]
    out: PathBuf,
}

impl QpNetBenchArgs {
    pub fn run(self) -> anyhow::Result<()> {
        realtime::cli::warn_if_debug_build();
        anyhow::ensure!(self.samples >= 10, "--samples must be >= 10");
        let _ = core_affinity::set_for_current(core_affinity::CoreId { id: self.cpu });
        let config = planner::config::PlannerConfig::from_file(&self.config)?;
        let robot = robot_model::Model::from_urdf_file(&config.urdf)?;
        let spec = config.qp_spec(&robot)?;
        let fast = QpNet::load_any_task(&self.model, &spec)?;
        let mut baseline = QpNet::load_any_task(&self.model, &spec)?;
        baseline.use_baseline_kernel();
        let mut bf16 = QpNet::load_any_task(&self.model, &spec)?;
        bf16.use_bf16_weights();
        let mut nets = [baseline, fast, bf16];
        let kernels = [
            nets[0].kernel_name(),
            nets[1].kernel_name(),
            "AVX2, bf16 weights",
        ];
        const CACHES: [&str; 3] = ["warm", "cold", "warmed"];
        let width = nets[0].meta.input_width;
        let mut output = vec![0.0; nets[0].meta.output_width];
        let mut evict = vec![1u8; EVICT_BYTES];
        let mut times = vec![vec![Vec::with_capacity(self.samples); CACHES.len()]; nets.len()];
        // How far the bf16 weights move the outputs (denormalised), against the f32 ones.
        let (mut reference_out, mut largest_change, mut largest_value) =
            (vec![0.0; nets[0].meta.output_width], 0.0f64, 0.0f64);
        let bar = ProgressBar::new(self.samples as u64);
        bar.set_style(
            ProgressStyle::with_template("qpnet [{bar:30}] {pos}/{len} ETA {eta}")
                .expect("constant template"),
        );
        let mut x = 0.37_f64;
        for _ in 0..self.samples {
            let input: Vec<f64> = (0..width)
                .map(|_| {
                    x = (x * 7.919 + 0.31).fract();
                    2.0 * x - 1.0
                })
                .collect();
            for (k, net) in nets.iter_mut().enumerate() {
                for (c, cache) in CACHES.iter().enumerate() {
                    match *cache {
                        "warm" => net.predict(&input, &mut output),
                        _ => {
                            // One write per cache line of a buffer past the L3's size.
                            for b in evict.iter_mut().step_by(64) {
                                *b = b.wrapping_add(1);
                            }
                            black_box(&evict);
                            if *cache == "warmed" {
                                net.warm();
                            }
                        }
                    }
                    let t0 = monotonic_ns();
                    net.predict(&input, &mut output);
                    times[k][c].push(monotonic_ns() - t0);
                    black_box(&output);
                }
                if k == 1 {
                    reference_out.copy_from_slice(&output);
                } else if k == 2 {
                    for (a, b) in output.iter().zip(&reference_out) {
                        largest_change = largest_change.max((a - b).abs());
                        largest_value = largest_value.max(b.abs());
                    }
                }
            }
            bar.inc(1);
        }
        bar.finish_and_clear();
        let mut rows = Vec::new();
        for (k, kernel) in kernels.iter().enumerate() {
            for (c, cache) in CACHES.iter().enumerate() {
                let mut h = report::intervals::histogram();
                for t in &times[k][c] {
                    h.record(*t)?;
                }
                rows.push(QpNetBenchRow {
                    kernel,
                    cache,
                    inference_ns: percentiles(&h),
                });
            }
        }
        let reference = rows
            .iter()
            .find(|r| r.kernel == kernels[1] && r.cache == "warm")
            .map_or(1, |r| r.inference_ns.p50.max(1));
        println!(
            "bench qpnet: {} on CPU {}, {} inferences per case, the cases in turn\n",
            self.model.display(),
            self.cpu,
            self.samples
        );
        println!(
            "| kernel | cache | p50 (us) | p99 | p99.9 | max | p50 / warm {} |",
            kernels[1]
        );
        println!("|---|---|---:|---:|---:|---:|---:|");
        for r in &rows {
            let p = &r.inference_ns;
            let us = |ns: u64| ns as f64 / 1000.0;
            println!(
                "| {} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.2} |",
                r.kernel,
                r.cache,
                us(p.p50),
                us(p.p99),
                us(p.p99_9),
                us(p.max),
                p.p50 as f64 / reference as f64
            );
        }
        println!(
            "\nbf16 weights: largest change of an output {largest_change:.3e} (the largest output is {largest_value:.3e})"
        );
        std::fs::create_dir_all(&self.out)?;
        Ok(realtime::cli::write_json_to(
            Some(&self.out.join("qpnet.json")),
            &rows,
        )?)
    }
}
