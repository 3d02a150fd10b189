//! The controller's settings file: the shipped one loads, bad values are refused with the
//! file and the field named.

use std::path::Path;

use rt_controller::config::{ConfigError, ControllerConfig};

fn shipped() -> String {
    std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/controller.toml"))
        .unwrap()
}

#[test]
fn the_shipped_settings_load() {
    let c = ControllerConfig::from_toml(&shipped(), Path::new("controller.toml")).unwrap();
    assert_eq!(c.period_ns(), 1_000_000);
    assert_eq!(c.timing.cpu, Some(1));
    assert!(c.gains.kp_kd().0.iter().all(|k| *k > 0.0));
}

#[test]
fn bad_settings_are_refused_by_field() {
    let cases = [
        ("period_s = 0.001", "period_s = 0.0", "loop.period_s"),
        ("priority = 80", "priority = 120", "loop.priority"),
        (
            "frequency_hz = [3.2,",
            "frequency_hz = [-3.2,",
            "gains.frequency_hz",
        ),
        (
            "frequency_hz = [3.2,",
            "frequency_hz = [90.0,",
            "gains.frequency_hz",
        ),
        (
            "max_torque_step = [4.0,",
            "max_torque_step = [0.0,",
            "watchdog.max_torque_step",
        ),
        (
            "state_stale_cycles = 3",
            "state_stale_cycles = 0",
            "watchdog.state_stale_cycles",
        ),
        (
            "max_plan_age_ms = 20.0",
            "max_plan_age_ms = -1.0",
            "watchdog.max_plan_age_ms",
        ),
        (
            "max_plan_age_ms = 20.0",
            "max_plan_age_ms = nan",
            "watchdog.max_plan_age_ms",
        ),
        (
            "overspeed_fraction = 0.95",
            "overspeed_fraction = 1.2",
            "hold.overspeed_fraction",
        ),
        (
            "overspeed_release_fraction = 0.85",
            "overspeed_release_fraction = 0.95",
            "hold.overspeed_release_fraction",
        ),
        (
            "overspeed_deceleration = [60.0,",
            "overspeed_deceleration = [2.0,",
            "hold.overspeed_deceleration",
        ),
    ];
    for (from, to, field) in cases {
        let text = shipped();
        assert!(text.contains(from), "{from}");
        let err = ControllerConfig::from_toml(&text.replacen(from, to, 1), Path::new("bad.toml"))
            .unwrap_err();
        let message = err.to_string();
        assert!(
            message.contains("bad.toml") && message.contains(field),
            "{message}"
        );
    }
    let err = ControllerConfig::from_toml(
        &shipped().replace("blend_cycles = 100", "blend_cycles = 100\nblend = 3"),
        Path::new("bad.toml"),
    )
    .unwrap_err();
    assert!(
        matches!(err, ConfigError::Parse { .. }) && err.to_string().contains("blend"),
        "{err}"
    );
    let err = ControllerConfig::from_toml(
        &shipped().replace(
            "damping_ratio = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]",
            "damping_ratio = [1.0]",
        ),
        Path::new("bad.toml"),
    )
    .unwrap_err();
    assert!(matches!(err, ConfigError::Parse { .. }), "{err}");
    assert!(matches!(
        ControllerConfig::from_file("/no/such.toml").unwrap_err(),
        ConfigError::Read { .. }
    ));
}
