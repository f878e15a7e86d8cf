//! D's own rows as the buffer (`rollout.source = "data"`): every row is a row of D, each
//! trajectory runs along D's own trajectory around its start for as long as it may and no
//! further, and the provenance columns say so.

use cobimo_data::{Column, Dataset, DatasetMeta, TableKind};
use cobimo_rollout::{
    BufferSource, RewardSource, RolloutConfig, SIMULATOR_MEMBER, Variant, data_rows,
};

/// 90 rows whose observations name their row: one episode ended by a terminal at row 19,
/// a time limit at row 39, a next observation off the next row's at row 59 (a splice), a
/// change of the `episode` column after row 74, then the last rows. Rewards and actions
/// name their row too.
fn spliced_data() -> Dataset {
    let mut ds = Dataset::empty(DatasetMeta::new("test", 2, 1, "test"));
    let mut episode = Vec::new();
    for i in 0..90 {
        let s = [i as f32, -(i as f32)];
        let next = if i == 59 {
            [1000.0, 0.0]
        } else {
            [i as f32 + 1.0, -(i as f32) - 1.0]
        };
        ds.push(&s, &[0.01 * i as f32], i as f32, &next, i == 19, i == 39);
        episode.push(if i <= 74 { 0 } else { 1 });
    }
    ds.episode = Some(episode);
    ds
}

fn i64s(ds: &Dataset, name: &str) -> Vec<i64> {
    match &ds.extra[name] {
        Column::I64(v) => v.clone(),
        other => panic!("{name}: {other:?}"),
    }
}

fn config(variant: Variant, size: usize) -> RolloutConfig {
    RolloutConfig {
        variant,
        k1: 4,
        k2: 3,
        size: Some(size),
        source: BufferSource::Data,
        ..Default::default()
    }
}

#[test]
fn every_row_is_ds_own_along_its_trajectory_as_far_as_it_runs() {
    let ds = spliced_data();
    for variant in [Variant::Cobimo, Variant::ForwardOnly, Variant::BackwardOnly] {
        let cfg = config(variant, 500);
        let (buf, stats) = data_rows(&ds, &cfg, 7).unwrap();
        assert_eq!(buf.len(), 500, "{variant:?}");
        assert_eq!(buf.meta.kind, TableKind::Buffer);
        let (offset, origin, trajectory) = (
            i64s(&buf, "offset"),
            i64s(&buf, "origin"),
            i64s(&buf, "trajectory"),
        );
        assert!(
            i64s(&buf, "member")
                .iter()
                .all(|&m| m == SIMULATOR_MEMBER as i64)
        );
        assert!(i64s(&buf, "candidate").iter().all(|&c| c == 0));
        assert!(buf.timeouts.iter().all(|&t| !t));
        let direction = match &buf.extra["direction"] {
            Column::Utf8(v) => v.clone(),
            other => panic!("{other:?}"),
        };
        for i in 0..buf.len() {
            let row = (origin[i] + offset[i]) as usize;
            assert_eq!(
                buf.observation(i),
                ds.observation(row),
                "{variant:?} row {i}"
            );
            assert_eq!(buf.action(i), ds.action(row));
            assert_eq!(buf.rewards[i], ds.rewards[row]);
            assert_eq!(buf.next_observation(i), ds.next_observation(row));
            assert_eq!(buf.terminals[i], ds.terminals[row]);
            let forward = offset[i] >= 0;
            assert_eq!(direction[i], if forward { "forward" } else { "backward" });
            assert!(
                if forward {
                    variant.forward() && offset[i] < 4
                } else {
                    variant.backward() && offset[i] >= -3
                },
                "{variant:?} row {i}: offset {}",
                offset[i]
            );
        }
        // Each trajectory's rows are consecutive rows of D that run on into each other,
        // and it stops only where D's trajectory does or the direction's k is used up.
        let mut starts: Vec<usize> = (0..buf.len())
            .filter(|&i| i == 0 || trajectory[i] != trajectory[i - 1])
            .collect();
        let complete = starts.len() - 1; // the last one may be cut to make N rows
        starts.push(buf.len());
        for w in starts.windows(2).take(complete) {
            let (first, last) = (w[0], w[1] - 1);
            for i in first..last {
                assert_eq!(offset[i + 1], offset[i] + 1, "{variant:?} row {i}");
                assert!(ds.continues((origin[i] + offset[i]) as usize));
            }
            let first_row = (origin[first] + offset[first]) as usize;
            let last_row = (origin[last] + offset[last]) as usize;
            let k2 = if variant.backward() { 3 } else { 0 };
            assert!(
                offset[first] == -k2 || first_row == 0 || !ds.continues(first_row - 1),
                "{variant:?}: trajectory from row {first_row} could have run back further"
            );
            if variant.forward() {
                assert!(
                    offset[last] == 3 || !ds.continues(last_row),
                    "{variant:?}: trajectory to row {last_row} could have run on"
                );
            } else {
                assert_eq!(offset[last], -1);
            }
        }
        assert_eq!(stats.trajectories as i64, trajectory[buf.len() - 1] + 1);
        assert_eq!(
            stats.forward.transitions + stats.backward.transitions,
            buf.len()
        );
        // The same seed gives the same rows; another seed other start states.
        let (again, _) = data_rows(&ds, &cfg, 7).unwrap();
        assert_eq!(again.observations, buf.observations);
        assert_eq!(i64s(&again, "origin"), origin);
        let (other, _) = data_rows(&ds, &cfg, 8).unwrap();
        assert_ne!(i64s(&other, "origin"), origin);
    }
}

/// Row 19 is terminal: a forward trajectory from row 17 keeps rows 17–19 and is counted
/// as ended by a terminal; none runs across it, and none starts a backward step at 20.
#[test]
fn terminals_end_trajectories_and_are_counted() {
    let ds = spliced_data();
    let (buf, stats) = data_rows(&ds, &config(Variant::ForwardOnly, 2000), 1).unwrap();
    let (offset, origin) = (i64s(&buf, "offset"), i64s(&buf, "origin"));
    let from_17 = (0..buf.len())
        .filter(|&i| origin[i] == 17 && offset[i] == 0)
        .count();
    assert!(from_17 > 0, "2000 rows start somewhere at row 17");
    let rows_from_17: Vec<i64> = (0..buf.len())
        .filter(|&i| origin[i] == 17)
        .map(|i| origin[i] + offset[i])
        .collect();
    assert!(rows_from_17.iter().all(|&r| (17..=19).contains(&r)));
    let ended = (17..=19).filter(|&o| origin.contains(&o)).count();
    assert!(stats.forward.ended.terminal >= ended);
    assert!(stats.forward.ended.terminal > 0 && stats.forward.cut_fraction > 0.0);
    let (bbuf, _) = data_rows(&ds, &config(Variant::BackwardOnly, 2000), 1).unwrap();
    let (boff, borig) = (i64s(&bbuf, "offset"), i64s(&bbuf, "origin"));
    assert!(
        (0..bbuf.len()).all(|i| borig[i] != 20 && borig[i] + boff[i] != 19),
        "no backward row runs from row 20 into the terminal row 19"
    );
}

/// D's rows keep their own rewards and next states: the fields that would replace them are
/// refused with `source = "data"`, naming them; a backward-only buffer of data without a
/// single two-row trajectory fails with a one-line cause.
#[test]
fn what_would_replace_ds_rows_is_refused() {
    let ds = spliced_data();
    let cfg = RolloutConfig {
        rewards: RewardSource::Simulator,
        ..config(Variant::Cobimo, 100)
    };
    let err = data_rows(&ds, &cfg, 0).unwrap_err().to_string();
    assert!(
        err.contains("source") && err.contains("leave rewards at \"model\""),
        "{err}"
    );
    let mut single = Dataset::empty(DatasetMeta::new("test", 2, 1, "test"));
    for i in 0..5 {
        single.push(&[i as f32, 0.0], &[0.0], 0.0, &[9.0, 9.0], false, true);
    }
    let err = data_rows(&single, &config(Variant::BackwardOnly, 10), 0)
        .unwrap_err()
        .to_string();
    assert!(err.contains("rollout.source = \"data\""), "{err}");
}
