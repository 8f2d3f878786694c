//! Generalised advantage estimation over `[T, K]` sequences.

/// Computes advantages and returns in place.
///
/// `rewards`, `dones` and `values` are `[T, K]` row-major (time-major);
/// `last_values` is `[K]`, the value of the state after the last step.
/// `dones[t]` marks that the episode ended at step `t` (no bootstrap across
/// it; truncation bootstrapping is folded into the reward by the caller).
#[allow(clippy::too_many_arguments)]
pub fn gae(
    rewards: &[f32],
    dones: &[bool],
    values: &[f32],
    last_values: &[f32],
    gamma: f32,
    lambda: f32,
    adv: &mut [f32],
    returns: &mut [f32],
) {
    let k = last_values.len();
    let t_len = rewards.len() / k;
    for (j, &last) in last_values.iter().enumerate() {
        let mut next_adv = 0.0f32;
        let mut next_v = last;
        for t in (0..t_len).rev() {
            let i = t * k + j;
            let nonterm = if dones[i] { 0.0 } else { 1.0 };
            let delta = rewards[i] + gamma * next_v * nonterm - values[i];
            next_adv = delta + gamma * lambda * nonterm * next_adv;
            adv[i] = next_adv;
            returns[i] = next_adv + values[i];
            next_v = values[i];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_two_steps_with_a_done() {
        // One sequence, T = 3, gamma 0.9, lambda 0.5, values [1, 2, 3], last 4,
        // rewards [1, 1, 1], done at t = 1.
        // t=2: delta = 1 + 0.9*4 - 3 = 1.6; adv2 = 1.6
        // t=1 (done): delta = 1 - 2 = -1; adv1 = -1
        // t=0: delta = 1 + 0.9*2 - 1 = 1.8; adv0 = 1.8 + 0.45*(-1) = 1.35
        let (mut adv, mut ret) = (vec![0.0; 3], vec![0.0; 3]);
        gae(
            &[1.0, 1.0, 1.0],
            &[false, true, false],
            &[1.0, 2.0, 3.0],
            &[4.0],
            0.9,
            0.5,
            &mut adv,
            &mut ret,
        );
        let want = [1.35f32, -1.0, 1.6];
        for (a, w) in adv.iter().zip(want) {
            assert!((a - w).abs() < 1e-6, "{adv:?}");
        }
        assert!(
            (ret[0] - 2.35).abs() < 1e-6
                && (ret[1] - 1.0).abs() < 1e-6
                && (ret[2] - 4.6).abs() < 1e-6
        );
    }

    #[test]
    fn sequences_are_independent() {
        // Two interleaved sequences (K = 2) give the same result as alone.
        let (mut a2, mut r2) = (vec![0.0; 4], vec![0.0; 4]);
        gae(
            &[1.0, 5.0, 1.0, 5.0],
            &[false; 4],
            &[0.5, 0.0, 0.5, 0.0],
            &[1.0, 0.0],
            0.99,
            0.95,
            &mut a2,
            &mut r2,
        );
        let (mut a1, mut r1) = (vec![0.0; 2], vec![0.0; 2]);
        gae(
            &[1.0, 1.0],
            &[false; 2],
            &[0.5, 0.5],
            &[1.0],
            0.99,
            0.95,
            &mut a1,
            &mut r1,
        );
        assert_eq!([a2[0], a2[2]], [a1[0], a1[1]]);
        assert_eq!([r2[0], r2[2]], [r1[0], r1[1]]);
    }
}
