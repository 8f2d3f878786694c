//! `codimad`: the one command line of the project.
//!
//! It is a thin layer: every subcommand parses flags and calls its module
//! of the `codimad` library (cli/src/lib.rs), which calls the simulation,
//! the server, the client and the policies.

use anyhow::Result;
use codimad::{
    agent, bench, deploy, eval, figures, golden, images, pipeline, plot, record, rollout, serve,
    train, train_student, watch,
};

/// mimalloc rather than the system allocator: a step at M = 64 moves
/// several 3 MiB buffers (observations, encoded bodies, socket reads), and
/// glibc returns such blocks to the kernel on free, so each step paid for
/// page faults on fresh pages (about a third of the HTTP step at M = 64).
#[global_allocator]
static ALLOC: mimalloc::MiMalloc = mimalloc::MiMalloc;
use clap::{Parser, Subcommand};

/// CoDiMAD: diffusion-based privileged distillation for multi-robot coordination.
#[derive(Parser)]
#[command(name = "codimad", version, about)]
struct Cli {
    #[command(subcommand)]
    cmd: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run a scripted or random team for whole episodes and print the task metric.
    Rollout(rollout::RolloutArgs),
    /// Benchmarks (`codimad bench env ...`).
    #[command(subcommand)]
    Bench(bench::BenchCmd),
    /// Write every observation channel of one state of each task as PNG.
    RenderObs(images::RenderObsArgs),
    /// Serve environments over HTTP (`/v1`) and zenoh (see docs/protocol.md).
    Serve(serve::ServeArgs),
    /// Train a recurrent MAPPO actor: the privileged oracle or MAPPO-Local.
    TrainMappo(train::TrainArgs),
    /// Learning curves of training runs as PNG.
    PlotTraining(plot::PlotArgs),
    /// Stage 2: roll the frozen oracle out and record the student dataset.
    Record(record::RecordArgs),
    /// Stage 3: train CoDiMAD, BC-RNN or CoDiMAD w/o RNN on a dataset.
    TrainStudent(train_student::TrainStudentArgs),
    /// What the student view of a dataset carries: object and goal in view,
    /// and how exactly the velocity channel gives the previous action away.
    DatasetStats(record::StatsArgs),
    /// Fig. 4 (multimodal oracle actions, what each student makes of them)
    /// and Fig. 5 (five rollouts) of two trained students.
    Figures(figures::FiguresArgs),
    /// Student learning curves (training, held-out, velocity blanked) as PNG.
    PlotStudents(plot::StudentPlotArgs),
    /// Student metric and collisions against the sensing radius, from
    /// `codimad eval --json` outputs, as PNG.
    PlotSensitivity(plot::SensitivityArgs),
    /// Evaluate a policy over seeds × episodes (task metric and collisions).
    Eval(eval::EvalArgs),
    /// The whole flow: oracle, MAPPO-Local, dataset, students, evaluation,
    /// figures and results.md (Table II), resumable.
    Pipeline(pipeline::PipelineArgs),
    /// Record a seeded in-process trajectory (safetensors) for client congruence tests.
    Golden(golden::GoldenArgs),
    /// Run a policy on the embedded server and watch it live in the browser
    /// (the viewer, docs/viewer.md) until Ctrl-C.
    Watch(watch::WatchArgs),
    /// One robot's agent of a robot-I/O session: its own observation in,
    /// its own command out, over zenoh (docs/deploy.md).
    Agent(agent::AgentArgs),
    /// A robot-I/O session with one agent process per robot, under zenoh
    /// access control: run episodes and print the metrics (docs/deploy.md).
    Deploy(deploy::DeployArgs),
}

fn main() -> Result<()> {
    // candle re-reads /proc/cpuinfo on every op when this is unset
    // (docs/benchmarks.md, "MAPPO training throughput"); both cores by default.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "2");
    }
    let cli = Cli::parse();
    match cli.cmd {
        Command::Rollout(a) => rollout::run(a),
        Command::Bench(b) => bench::run(b),
        Command::RenderObs(a) => images::run(a),
        Command::Serve(a) => serve::run(a),
        Command::TrainMappo(a) => train::run(a),
        Command::PlotTraining(a) => plot::run(a),
        Command::Record(a) => record::run(a),
        Command::TrainStudent(a) => train_student::run(a),
        Command::DatasetStats(a) => record::stats(a),
        Command::Figures(a) => figures::run(a),
        Command::PlotStudents(a) => plot::students(a),
        Command::PlotSensitivity(a) => plot::sensitivity(a),
        Command::Eval(a) => eval::run(a),
        Command::Golden(a) => golden::run(a),
        Command::Pipeline(a) => pipeline::run(a),
        Command::Watch(a) => watch::run(a),
        Command::Agent(a) => agent::run(a),
        Command::Deploy(a) => deploy::run(a),
    }
}
