//! Each task is solvable and not trivial: over 200 seeds the scripted team
//! is clearly above random, and one robot alone rarely delivers the box.

use codimad_sim::*;

fn summary(task: TaskKind, team: TeamKind, n: usize) -> RolloutSummary {
    let cfg =
        EnvConfig::with_overrides(task, &serde_json::json!({"common": {"n_robots": n}})).unwrap();
    RolloutSummary::from_infos(&rollout_team(&cfg, team.into(), 200, 1000, 64, |_| {}).unwrap())
}

#[test]
fn scripted_teams_beat_random_on_every_task() {
    for task in TaskKind::ALL {
        let s = summary(task, TeamKind::Scripted, 3);
        let r = summary(task, TeamKind::Random, 3);
        eprintln!("{task}: scripted {s:?}\n{task}: random {r:?}");
        assert!(
            s.metric_mean >= r.metric_mean + 40.0,
            "{task}: {} vs {}",
            s.metric_mean,
            r.metric_mean
        );
        assert!(
            s.success_rate >= 75.0,
            "{task}: scripted success {}",
            s.success_rate
        );
        assert!(
            r.success_rate <= 5.0,
            "{task}: random success {}",
            r.success_rate
        );
    }
}

#[test]
fn one_robot_alone_rarely_delivers_the_box_but_the_team_does() {
    let solo = summary(TaskKind::BoxPushing, TeamKind::Scripted, 1);
    let team = summary(TaskKind::BoxPushing, TeamKind::Scripted, 3);
    eprintln!("box solo {solo:?}\nbox team {team:?}");
    // Friction 0.9: one robot pressing at full speed creeps the box at
    // 4 units/s (so the task gives a learning signal before the team
    // coordinates); two push it at about 34. Alone it rarely arrives in time.
    assert!(solo.success_rate <= 15.0, "solo {}", solo.success_rate);
    assert!(team.success_rate >= 80.0, "team {}", team.success_rate);
    assert!(team.success_rate >= solo.success_rate + 60.0);
}
