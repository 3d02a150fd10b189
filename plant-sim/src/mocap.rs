//! The emulated motion-capture system: samples the true pose of the target cube at its own
//! rate (simulated time), adds Gaussian noise, and releases each sample after a latency, as
//! a real tracker's pipeline does. Samples wait in a fixed ring, so nothing allocates.

use shm_schema::messages::{NO_ROTATION_WXYZ, TargetMeasurement};

use crate::scenario::SplitMix64;
use crate::scene::MotionCapture;

/// Samples that can wait for release at once: latency / period must stay below this.
pub const MAX_PENDING: usize = 256;

#[derive(Debug, thiserror::Error)]
#[error(
    "motion_capture.latency_s = {latency_s} at rate_hz = {rate_hz} keeps {pending} samples in flight; at most {MAX_PENDING} are supported"
)]
pub struct MocapLatencyTooLong {
    pub latency_s: f64,
    pub rate_hz: f64,
    pub pending: usize,
}

pub struct MotionCaptureEmulator {
    period_ns: u64,
    latency_ns: u64,
    position_noise_m: f64,
    orientation_noise_rad: f64,
    next_sample_ns: u64,
    rng: SplitMix64,
    pending: [TargetMeasurement; MAX_PENDING],
    head: usize,
    len: usize,
    seq: u64,
}

impl MotionCaptureEmulator {
    pub fn new(settings: &MotionCapture, seed: u64) -> Result<Self, MocapLatencyTooLong> {
        let period_ns = ((1e9 / settings.rate_hz).round() as u64).max(1);
        let latency_ns = (settings.latency_s * 1e9).round() as u64;
        let in_flight = (latency_ns / period_ns) as usize + 2;
        if in_flight > MAX_PENDING {
            return Err(MocapLatencyTooLong {
                latency_s: settings.latency_s,
                rate_hz: settings.rate_hz,
                pending: in_flight,
            });
        }
        let empty = TargetMeasurement::motion_capture(0, 0, 0, [0.0; 3], NO_ROTATION_WXYZ);
        Ok(Self {
            period_ns,
            latency_ns,
            position_noise_m: settings.position_noise_m,
            orientation_noise_rad: settings.orientation_noise_rad,
            next_sample_ns: 0,
            rng: SplitMix64::new(seed ^ 0x0ca9_7e00),
            pending: [empty; MAX_PENDING],
            head: 0,
            len: 0,
            seq: 0,
        })
    }

    /// Call once per physics step with the simulated time and the cube's true pose; `release`
    /// gets every measurement due now, oldest first. Allocation-free.
    pub fn on_step(
        &mut self,
        sim_time_ns: u64,
        position: [f64; 3],
        orientation_wxyz: [f64; 4],
        mut release: impl FnMut(&TargetMeasurement),
    ) {
        if sim_time_ns >= self.next_sample_ns {
            self.next_sample_ns += self.period_ns;
            let sample = self.measure(sim_time_ns, position, orientation_wxyz);
            if self.len == MAX_PENDING {
                // Cannot happen with the latency checked in `new`; drop the oldest if it does.
                self.head = (self.head + 1) % MAX_PENDING;
                self.len -= 1;
            }
            self.pending[(self.head + self.len) % MAX_PENDING] = sample;
            self.len += 1;
        }
        while self.len > 0 {
            let oldest = &self.pending[self.head];
            if oldest.sim_time_ns + self.latency_ns > sim_time_ns {
                break;
            }
            release(oldest);
            self.head = (self.head + 1) % MAX_PENDING;
            self.len -= 1;
        }
    }

    fn measure(&mut self, sim_time_ns: u64, p: [f64; 3], q: [f64; 4]) -> TargetMeasurement {
        self.seq += 1;
        let sigma_p = self.position_noise_m;
        let position = if sigma_p > 0.0 {
            p.map(|x| x + sigma_p * self.rng.next_gaussian())
        } else {
            p
        };
        let orientation_wxyz = if self.orientation_noise_rad > 0.0 {
            let axis = [
                self.rng.next_gaussian(),
                self.rng.next_gaussian(),
                self.rng.next_gaussian(),
            ];
            let n = axis.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
            let angle = self.orientation_noise_rad * self.rng.next_gaussian();
            let (s, c) = (0.5 * angle).sin_cos();
            let noise = [c, s * axis[0] / n, s * axis[1] / n, s * axis[2] / n];
            quat_mul(noise, q)
        } else {
            q
        };
        TargetMeasurement::motion_capture(self.seq, sim_time_ns, 0, position, orientation_wxyz)
    }
}

/// Hamilton product of quaternions (w, x, y, z).
fn quat_mul(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    [
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    ]
}
