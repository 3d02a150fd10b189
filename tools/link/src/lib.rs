//! link: the bridge that joins two iceoryx2 domains (two hosts, or two prefixes on one
//! machine) over Zenoh, so the planner, perception and monitors can run away from the
//! real-time computer.
//!
//! The carrying is iceoryx2's own Zenoh link (`iceoryx2-link`, its tunnel backend and Zenoh
//! carrier) in a binary of its own, `vocam-zenoh-tunnel` (`tools/link/tunnel`, a separate
//! cargo workspace built by `tools/setup`: it alone needs zenoh's ~380 crates). This crate
//! makes it a supervised vocam process: it
//! creates the forwarded channels in its domain first (with the stack's schema attribute
//! and settings, which the tunnel's mirrors do not carry), writes the tunnel's iceoryx2
//! and Zenoh configurations, starts it as a child that dies with it, sees its node come
//! up in the right domain before the first heartbeat, counts what crosses, and reports
//! the tunnel's CPU time per message at the end ([`tunnel`], [`flow`]; the process
//! itself: [`process`]).

pub mod delay;
pub mod flow;
pub mod process;
pub mod tunnel;
