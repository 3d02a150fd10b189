//! `vocam replay`: a recording's own messages published again into a stack, to make a fresh
//! planner or perception see what the recorded one saw.
//!
//! Messages go out in the order of their log times (the recorder writes each poll channel
//! by channel; a window of [`REORDER_WINDOW_NS`] of log time puts them back in order) on
//! the channels chosen, at one of three paces:
//! - `recorded`: as far apart as they were recorded;
//! - `fast`: back to back;
//! - `lockstep`: back to back, except that at each state a recorded plan or refusal was
//!   made from, it waits for the stack's planner to answer that state (a plan or a
//!   refusal naming it): a lockstep planner (`planner --lockstep`) then plans from exactly
//!   the recorded planning states with the inputs it had, whatever its speed. Its plans are
//!   compared with the recorded ones, trajectory bit for bit.

use std::cmp::Reverse;
use std::collections::{BTreeMap, BinaryHeap};
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use shm_schema::messages::{
    CameraFrame, Heartbeat, ImageEmbedding, ObstacleDescription, Plan, PlanRefusal, RobotState,
    TargetMeasurement, TorqueCommand,
};
use shm_schema::{Channel, StackNames, loan_default_frame, notifier, recording_subscriber};

use crate::read::{for_each_message, topics};
use shm_schema::raw::{CHANNEL_KEY, MESSAGE_ENCODING, RawMessage, check_channel, zeroed};

/// Messages are put back in log-time order within this much log time.
pub const REORDER_WINDOW_NS: u64 = 1_000_000_000;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Pace {
    Recorded,
    Fast,
    Lockstep,
}

/// Publish a recording's messages into a stack (or list what it holds).
#[derive(Debug, clap::Args)]
pub struct ReplayArgs {
    /// The recording (`run.mcap`, or a killed recorder's `run.mcap.partial`).
    recording: PathBuf,
    /// List the recording's topics with their schemas and counts, and publish nothing.
    #[arg(long)]
    list: bool,
    /// iceoryx2 prefix of the stack to publish into.
    #[arg(long, default_value = "vocam_")]
    prefix: String,
    #[arg(long, default_value = "vocam")]
    root: String,
    /// The stack channels to publish, comma separated (robot_state, torque_command, plan,
    /// plan_refusal, target, obstacles, camera_frame, image_embedding, heartbeat).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "robot_state,target,obstacles"
    )]
    channels: Vec<String>,
    #[arg(long, value_enum, default_value = "recorded")]
    pace: Pace,
    /// With `--pace lockstep`: how long to wait for the planner's answer to a state (s).
    #[arg(long, default_value_t = 10.0)]
    answer_timeout_s: f64,
    /// Fail unless every recorded plan was made again, bit for bit (`--pace lockstep`).
    #[arg(long)]
    expect_same_plans: bool,
}

/// How the replayed plans compared with the recorded ones.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct PlanComparison {
    pub recorded: u64,
    pub answered: u64,
    pub same: u64,
    /// The first states whose new plan differs (or that were answered otherwise).
    pub differing_states: Vec<u64>,
}

#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ReplayReport {
    pub published: BTreeMap<&'static str, u64>,
    pub cut_off: Option<String>,
    pub plans: Option<PlanComparison>,
}

/// The parts of a plan a replay must reproduce: what the controller tracks.
fn trajectory_bytes(plan: &Plan) -> Vec<u8> {
    let mut out = Vec::new();
    out.extend_from_slice(&plan.knots.to_le_bytes());
    out.extend_from_slice(&plan.dt.to_bits().to_le_bytes());
    for rows in [&plan.q, &plan.v, &plan.a] {
        for x in rows.iter().flatten() {
            out.extend_from_slice(&x.to_bits().to_le_bytes());
        }
    }
    out
}

/// A recorded answer to a planning state.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Answer {
    Plan(Vec<u8>),
    Refusal(u32),
}

struct Outputs {
    states: Option<Publisher<ipc::Service, RobotState, ()>>,
    commands: Option<Publisher<ipc::Service, TorqueCommand, ()>>,
    plans: Option<Publisher<ipc::Service, Plan, ()>>,
    refusals: Option<Publisher<ipc::Service, PlanRefusal, ()>>,
    targets: Option<Publisher<ipc::Service, TargetMeasurement, ()>>,
    obstacles: Option<Publisher<ipc::Service, ObstacleDescription, ()>>,
    frames: Option<Publisher<ipc::Service, CameraFrame, ()>>,
    embeddings: Option<Publisher<ipc::Service, ImageEmbedding, ()>>,
    heartbeats: Option<Publisher<ipc::Service, Heartbeat, ()>>,
}

fn publisher_if_chosen<T: RawMessage>(
    node: &Node<ipc::Service>,
    names: &StackNames,
    chosen: &[Channel],
) -> anyhow::Result<Option<Publisher<ipc::Service, T, ()>>> {
    if !chosen.contains(&T::CHANNEL) {
        return Ok(None);
    }
    Ok(Some(shm_schema::publisher::<T>(node, names, T::CHANNEL)?))
}

fn send<T: RawMessage + Copy>(
    publisher: &Option<Publisher<ipc::Service, T, ()>>,
    topic: &str,
    data: &[u8],
) -> anyhow::Result<bool> {
    let Some(p) = publisher else {
        return Ok(false);
    };
    let mut message = zeroed::<T>();
    T::decode_into(data, &mut message, topic)?;
    p.send_copy(message)
        .map_err(|e| anyhow::anyhow!("publishing {topic}: {e:?}"))?;
    Ok(true)
}

/// A message kept for the reorder window.
struct Pending {
    channel: Channel,
    topic: String,
    data: Vec<u8>,
}

impl ReplayArgs {
    pub fn run(self) -> anyhow::Result<()> {
        if self.list {
            let (topics, end) = topics(&self.recording)?;
            println!("| topic | schema | encoding | messages | seconds |\n|---|---|---|---:|---:|");
            for t in &topics {
                println!(
                    "| {} | {} | {} | {} | {:.2} |",
                    t.topic,
                    t.schema,
                    t.message_encoding,
                    t.messages,
                    (t.last_log_time_ns - t.first_log_time_ns) as f64 * 1e-9
                );
            }
            if let Some(why) = end.cut_off {
                println!(
                    "\n(the recording is cut off after {} messages: {why})",
                    end.messages
                );
            }
            return Ok(());
        }
        let report = replay(&self)?;
        for (channel, n) in &report.published {
            println!("replay: {n:8} {channel}");
        }
        if let Some(why) = &report.cut_off {
            println!("replay: the recording is cut off ({why}); published up to its end");
        }
        if let Some(c) = &report.plans {
            println!(
                "replay: {} recorded planning states, {} answered, {} plans the same bit for bit{}",
                c.recorded,
                c.answered,
                c.same,
                if c.differing_states.is_empty() {
                    String::new()
                } else {
                    format!("; differing at states {:?}", c.differing_states)
                }
            );
            if self.expect_same_plans && (c.same != c.recorded || c.answered != c.recorded) {
                bail!("the replayed planner did not make the recorded plans");
            }
        } else if self.expect_same_plans {
            bail!("--expect-same-plans needs --pace lockstep");
        }
        Ok(())
    }
}

fn channel_named(name: &str) -> anyhow::Result<Channel> {
    Channel::ALL
        .into_iter()
        .find(|c| c.leaf() == name)
        .with_context(|| {
            let all: Vec<&str> = Channel::ALL.iter().map(|c| c.leaf()).collect();
            format!(
                "--channels: no channel '{name}' (channels: {})",
                all.join(", ")
            )
        })
}

/// The recorded answers (plans and refusals) by the state they were made from.
fn recorded_answers(path: &Path) -> anyhow::Result<BTreeMap<u64, Answer>> {
    let mut answers = BTreeMap::new();
    let mut error = None;
    for_each_message(path, |m| {
        if m.message_encoding != MESSAGE_ENCODING {
            return ControlFlow::Continue(());
        }
        let decoded = match m.metadata.get(CHANNEL_KEY).map(String::as_str) {
            Some("plan") => check_channel::<Plan>(m.topic, m.schema, m.metadata).and_then(|()| {
                let mut p = zeroed::<Plan>();
                Plan::decode_into(m.data, &mut p, m.topic)
                    .map(|()| Some((p.state_seq, Answer::Plan(trajectory_bytes(&p)))))
            }),
            Some("plan_refusal") => check_channel::<PlanRefusal>(m.topic, m.schema, m.metadata)
                .and_then(|()| {
                    let mut r = zeroed::<PlanRefusal>();
                    PlanRefusal::decode_into(m.data, &mut r, m.topic)
                        .map(|()| Some((r.state_seq, Answer::Refusal(r.reason))))
                }),
            _ => Ok(None),
        };
        match decoded {
            Ok(Some((state, answer))) => {
                answers.insert(state, answer);
                ControlFlow::Continue(())
            }
            Ok(None) => ControlFlow::Continue(()),
            Err(e) => {
                error = Some(e);
                ControlFlow::Break(())
            }
        }
    })?;
    match error {
        Some(e) => Err(e.into()),
        None => Ok(answers),
    }
}

/// Waits for the stack's answer to state `seq`.
fn wait_for_answer(
    plans: &Subscriber<ipc::Service, Plan, ()>,
    refusals: &Subscriber<ipc::Service, PlanRefusal, ()>,
    seq: u64,
    timeout: Duration,
) -> anyhow::Result<Answer> {
    let give_up = Instant::now() + timeout;
    loop {
        while let Some(p) = plans.receive().context("receiving plans")? {
            if p.payload().state_seq == seq {
                return Ok(Answer::Plan(trajectory_bytes(p.payload())));
            }
        }
        while let Some(r) = refusals.receive().context("receiving refusals")? {
            if r.payload().state_seq == seq {
                return Ok(Answer::Refusal(r.payload().reason));
            }
        }
        if Instant::now() > give_up {
            bail!(
                "no plan or refusal for state {seq} within {:.1} s: is a planner running on this \
                 stack, in --lockstep, at the recorded rate?",
                timeout.as_secs_f64()
            );
        }
        std::thread::sleep(Duration::from_micros(100));
    }
}

pub fn replay(args: &ReplayArgs) -> anyhow::Result<ReplayReport> {
    let chosen: Vec<Channel> = args
        .channels
        .iter()
        .map(|c| channel_named(c.trim()))
        .collect::<anyhow::Result<_>>()?;
    let lockstep = args.pace == Pace::Lockstep;
    if lockstep && !chosen.contains(&Channel::RobotState) {
        bail!("--pace lockstep replays the robot states (add robot_state to --channels)");
    }
    if lockstep && (chosen.contains(&Channel::Plan) || chosen.contains(&Channel::PlanRefusal)) {
        bail!("--pace lockstep compares the stack's own plans: do not replay plan or plan_refusal");
    }
    if !(args.answer_timeout_s.is_finite() && args.answer_timeout_s > 0.0) {
        bail!("--answer-timeout-s must be > 0");
    }
    let answers = if lockstep {
        Some(recorded_answers(&args.recording)?)
    } else {
        None
    };
    let names = StackNames::new(args.prefix.clone(), args.root.clone());
    let node = names.node()?;
    let out = Outputs {
        states: publisher_if_chosen(&node, &names, &chosen)?,
        commands: publisher_if_chosen(&node, &names, &chosen)?,
        plans: publisher_if_chosen(&node, &names, &chosen)?,
        refusals: publisher_if_chosen(&node, &names, &chosen)?,
        targets: publisher_if_chosen(&node, &names, &chosen)?,
        obstacles: publisher_if_chosen(&node, &names, &chosen)?,
        frames: publisher_if_chosen(&node, &names, &chosen)?,
        embeddings: publisher_if_chosen(&node, &names, &chosen)?,
        heartbeats: publisher_if_chosen(&node, &names, &chosen)?,
    };
    // Each replayed state, target or embedding is announced on its event service, as its
    // process does, so the loops that sleep on them wake for it.
    let notifiers = chosen
        .iter()
        .filter_map(|c| c.ready_signal().map(|signal| (*c, signal)))
        .map(|(c, signal)| Ok((c, notifier(&node, &names, signal)?)))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let answer_subs = if lockstep {
        Some((
            recording_subscriber::<Plan>(&node, &names, Channel::Plan)?,
            recording_subscriber::<PlanRefusal>(&node, &names, Channel::PlanRefusal)?,
        ))
    } else {
        None
    };
    let mut comparison = answers.as_ref().map(|a| PlanComparison {
        recorded: a.len() as u64,
        ..PlanComparison::default()
    });
    let mut report = ReplayReport::default();
    let mut heap: BinaryHeap<Reverse<(u64, u64)>> = BinaryHeap::new();
    let mut pending: BTreeMap<u64, (u64, Pending)> = BTreeMap::new();
    let mut order = 0u64;
    let mut pace_origin: Option<(u64, Instant)> = None;
    let timeout = Duration::from_secs_f64(args.answer_timeout_s);

    let mut publish = |log_time: u64, p: Pending| -> anyhow::Result<()> {
        if args.pace == Pace::Recorded {
            let (t0, start) = *pace_origin.get_or_insert((log_time, Instant::now()));
            let due = start + Duration::from_nanos(log_time.saturating_sub(t0));
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
        }
        let topic = p.topic.as_str();
        let sent = match p.channel {
            Channel::RobotState => send(&out.states, topic, &p.data)?,
            Channel::TorqueCommand => send(&out.commands, topic, &p.data)?,
            Channel::Plan => send(&out.plans, topic, &p.data)?,
            Channel::PlanRefusal => send(&out.refusals, topic, &p.data)?,
            Channel::Target => send(&out.targets, topic, &p.data)?,
            Channel::Obstacles => send(&out.obstacles, topic, &p.data)?,
            Channel::ImageEmbedding => send(&out.embeddings, topic, &p.data)?,
            Channel::Heartbeat => send(&out.heartbeats, topic, &p.data)?,
            Channel::CameraFrame => match &out.frames {
                None => false,
                Some(publisher) => {
                    let mut sample = loan_default_frame(publisher)
                        .map_err(|e| anyhow::anyhow!("loaning a camera frame: {e:?}"))?;
                    CameraFrame::decode_into(&p.data, sample.payload_mut(), topic)?;
                    sample
                        .send()
                        .map_err(|e| anyhow::anyhow!("publishing {topic}: {e:?}"))?;
                    true
                }
            },
        };
        if !sent {
            return Ok(());
        }
        if let Some((_, notifier)) = notifiers.iter().find(|(c, _)| *c == p.channel) {
            notifier
                .notify()
                .map_err(|e| anyhow::anyhow!("notifying after {topic}: {e:?}"))?;
        }
        *report.published.entry(p.channel.leaf()).or_default() += 1;
        if let (Channel::RobotState, Some(answers), Some((plans, refusals)), Some(c)) =
            (p.channel, &answers, &answer_subs, &mut comparison)
        {
            let mut state = zeroed::<RobotState>();
            RobotState::decode_into(&p.data, &mut state, topic)?;
            if let Some(recorded) = answers.get(&state.seq) {
                let answer = wait_for_answer(plans, refusals, state.seq, timeout)?;
                c.answered += 1;
                if answer == *recorded {
                    c.same += 1;
                } else if c.differing_states.len() < 10 {
                    c.differing_states.push(state.seq);
                }
            }
        }
        Ok(())
    };

    let mut failure: Option<anyhow::Error> = None;
    let end = for_each_message(&args.recording, |m| {
        if m.message_encoding != MESSAGE_ENCODING {
            return ControlFlow::Continue(());
        }
        let Some(channel) = m
            .metadata
            .get(CHANNEL_KEY)
            .and_then(|c| channel_named(c).ok())
            .filter(|c| chosen.contains(c))
        else {
            return ControlFlow::Continue(());
        };
        if let Err(e) = check_layout(channel, m.topic, m.schema, m.metadata) {
            failure = Some(e);
            return ControlFlow::Break(());
        }
        order += 1;
        heap.push(Reverse((m.log_time_ns, order)));
        pending.insert(
            order,
            (
                m.log_time_ns,
                Pending {
                    channel,
                    topic: m.topic.to_string(),
                    data: m.data.to_vec(),
                },
            ),
        );
        // Everything a window older than the newest message is in order: publish it.
        while let Some(Reverse((t, k))) = heap.peek().copied() {
            if t + REORDER_WINDOW_NS > m.log_time_ns {
                break;
            }
            heap.pop();
            let (t, p) = pending.remove(&k).expect("every queued message is pending");
            if let Err(e) = publish(t, p) {
                failure = Some(e);
                return ControlFlow::Break(());
            }
        }
        ControlFlow::Continue(())
    })?;
    if let Some(e) = failure {
        return Err(e);
    }
    while let Some(Reverse((_, k))) = heap.pop() {
        let (t, p) = pending.remove(&k).expect("every queued message is pending");
        publish(t, p)?;
    }
    report.cut_off = end.cut_off;
    report.plans = comparison;
    Ok(report)
}

fn check_layout(
    channel: Channel,
    topic: &str,
    schema: &str,
    metadata: &BTreeMap<String, String>,
) -> anyhow::Result<()> {
    let checked = match channel {
        Channel::RobotState => check_channel::<RobotState>(topic, schema, metadata),
        Channel::TorqueCommand => check_channel::<TorqueCommand>(topic, schema, metadata),
        Channel::Plan => check_channel::<Plan>(topic, schema, metadata),
        Channel::PlanRefusal => check_channel::<PlanRefusal>(topic, schema, metadata),
        Channel::Target => check_channel::<TargetMeasurement>(topic, schema, metadata),
        Channel::Obstacles => check_channel::<ObstacleDescription>(topic, schema, metadata),
        Channel::CameraFrame => check_channel::<CameraFrame>(topic, schema, metadata),
        Channel::ImageEmbedding => check_channel::<ImageEmbedding>(topic, schema, metadata),
        Channel::Heartbeat => check_channel::<Heartbeat>(topic, schema, metadata),
    };
    Ok(checked?)
}
