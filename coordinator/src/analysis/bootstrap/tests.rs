use super::*;

/// The definition, one resample at a time: what the blocked code must
/// reproduce bit for bit (it is the code that aggregated every stored
/// report before the blocks).
fn one_at_a_time(b: &Bootstrap, stream: u64, samples: &[&[f64]], estimators: &[Estimator]) -> Vec<Interval> {
    let n = samples[0].len();
    let mut rng = ChaCha8Rng::seed_from_u64(b.seed);
    rng.set_stream(stream);
    let reps = b.reps.max(1);
    let mut stats = vec![Vec::new(); samples.len() * estimators.len()];
    let orders = value_orders(samples);
    let mut counts = vec![0usize; n];
    for _ in 0..reps {
        counts.iter_mut().for_each(|c| *c = 0);
        (0..n).for_each(|_| counts[rng.random_range(0..n)] += 1);
        for (k, (x, order)) in samples.iter().zip(&orders).enumerate() {
            for (e, est) in estimators.iter().enumerate() {
                let v = match est {
                    Estimator::Mean => x.iter().zip(&counts).map(|(v, &c)| v * c as f64).sum::<f64>() / n as f64,
                    Estimator::Iqm => walk(x, order, &counts),
                };
                stats[k * estimators.len() + e].push(v);
            }
        }
    }
    let tail = (1.0 - b.level.clamp(0.0, 1.0)) / 2.0;
    stats
        .into_iter()
        .map(|mut s| {
            s.sort_by(f64::total_cmp);
            Interval { lo: type7(&s, tail), hi: type7(&s, 1.0 - tail) }
        })
        .collect()
}

fn walk(x: &[f64], order: &[usize], counts: &[usize]) -> f64 {
    let n = x.len();
    let (cut, keep) = (n / 4, n - 2 * (n / 4));
    let (mut pos, mut sum) = (0, 0.0);
    for &i in order {
        let (from, to) = (pos.max(cut), (pos + counts[i]).min(cut + keep));
        if to > from {
            sum += x[i] * (to - from) as f64;
        }
        pos += counts[i];
    }
    sum / keep as f64
}

fn type7(s: &[f64], q: f64) -> f64 {
    let h = (s.len() - 1) as f64 * q.clamp(0.0, 1.0);
    let (lo, frac) = (h.floor() as usize, h - h.floor());
    match s.get(lo + 1) {
        Some(next) if frac > 0.0 => s[lo] + frac * (next - s[lo]),
        _ => s[lo],
    }
}

fn bits(v: &[Interval]) -> Vec<(u64, u64)> {
    v.iter().map(|i| (i.lo.to_bits(), i.hi.to_bits())).collect()
}

/// Samples of every awkward kind: signed zeros, ties, negatives, wide
/// magnitudes, a constant one.
fn samples(n: usize, rng: &mut ChaCha8Rng) -> Vec<Vec<f64>> {
    vec![
        (0..n).map(|_| rng.random_range(-1.0..1.0)).collect(),
        (0..n).map(|i| if i % 2 == 0 { 0.0 } else { -0.0 }).collect(),
        (0..n).map(|_| f64::from(rng.random_range(0..3u8))).collect(),
        (0..n).map(|_| rng.random_range(-30.0f64..30.0).exp()).collect(),
        vec![0.125; n],
    ]
}

#[test]
fn blocks_give_the_bits_of_one_resample_at_a_time() {
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    let both = [Estimator::Mean, Estimator::Iqm];
    for n in 1..=13 {
        let owned = samples(n, &mut rng);
        let refs: Vec<&[f64]> = owned.iter().map(Vec::as_slice).collect();
        for (reps, level) in [(1, 0.95), (255, 0.95), (256, 0.5), (257, 0.0), (1_000, 1.0), (1_000, 0.9)] {
            let b = Bootstrap { reps, level, seed: n as u64 };
            let got = b.intervals(3, &refs, &both).expect("equal lengths");
            assert_eq!(bits(&got), bits(&one_at_a_time(&b, 3, &refs, &both)), "n {n}, reps {reps}, level {level}");
        }
    }
}

#[test]
fn the_portable_and_the_avx2_code_agree_bit_for_bit() {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let owned = samples(10, &mut rng);
    let refs: Vec<&[f64]> = owned.iter().map(Vec::as_slice).collect();
    let orders = value_orders(&refs);
    let mut block = Block { counts: vec![0.0; 10 * BLOCK], sums: vec![0.0; BLOCK], pos: vec![0.0; BLOCK], len: 200 };
    for r in 0..block.len {
        (0..10).for_each(|_| block.counts[rng.random_range(0..10) * BLOCK + r] += 1.0);
    }
    let est = [Estimator::Mean, Estimator::Iqm];
    let (mut a, mut b) = (vec![Vec::new(); 10], vec![Vec::new(); 10]);
    block.statistics(&refs, &orders, &est, &mut a);
    block.statistics_any(&refs, &orders, &est, &mut b);
    let to_bits = |v: &[Vec<f64>]| v.iter().flatten().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(to_bits(&a), to_bits(&b));
    assert_eq!(a[0].len(), 200);
}

#[test]
fn percentile_bootstrap_on_a_tiny_sample() {
    // Resampling {0, 1} twice gives means 0, 0.5, 1 with probabilities
    // 1/4, 1/2, 1/4. With 10,000 resamples the 2.5% and 97.5% quantiles
    // fall inside the blocks of zeros and ones, so the interval is [0, 1];
    // at the 40% level the quantiles 30% and 70% fall in the 0.5 block.
    let b = Bootstrap { reps: 10_000, level: 0.95, seed: 7 };
    let x = [0.0, 1.0];
    let ci = b.intervals(0, &[&x], &[Estimator::Mean]).unwrap();
    assert_eq!(ci, vec![Interval { lo: 0.0, hi: 1.0 }]);
    let narrow = Bootstrap { level: 0.4, ..b }.intervals(0, &[&x], &[Estimator::Mean]).unwrap();
    assert_eq!(narrow, vec![Interval { lo: 0.5, hi: 0.5 }]);
    // A constant sample has a degenerate interval.
    let c = b.intervals(1, &[&[3.0, 3.0, 3.0]], &[Estimator::Mean, Estimator::Iqm]).unwrap();
    assert_eq!(c, vec![Interval { lo: 3.0, hi: 3.0 }; 2]);
}

#[test]
fn bootstrap_is_seeded_and_shares_resamples() {
    let b = Bootstrap { reps: 2_000, level: 0.95, seed: 3 };
    let x = [0.1, 0.5, 0.2, 0.9, 0.4];
    let mean = x.iter().sum::<f64>() / 5.0;
    let y: Vec<f64> = x.iter().map(|v| 2.0 * v + 1.0).collect();
    let a = b.intervals(5, &[&x, &y], &[Estimator::Mean, Estimator::Iqm]).unwrap();
    assert_eq!(a, b.intervals(5, &[&x, &y], &[Estimator::Mean, Estimator::Iqm]).unwrap());
    // The same resamples: y's interval is x's mapped through 2v + 1.
    assert!((a[2].lo - (2.0 * a[0].lo + 1.0)).abs() < 1e-12);
    assert!((a[3].hi - (2.0 * a[1].hi + 1.0)).abs() < 1e-12);
    assert!(a[0].lo <= mean && mean <= a[0].hi);
    assert_ne!(a, b.intervals(6, &[&x, &y], &[Estimator::Mean, Estimator::Iqm]).unwrap());
    assert_eq!(b.intervals(0, &[&x, &[1.0]], &[Estimator::Mean]), None);
}

#[test]
fn trimmed_sums_give_the_iqm_of_each_resample() {
    let x: [f64; 9] = [5.0, -1.0, 3.0, 3.0, 8.0, 0.5, 2.0, 9.0, 4.0];
    let mut order: Vec<usize> = (0..x.len()).collect();
    order.sort_by(|&a, &b| x[a].total_cmp(&x[b]));
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for _ in 0..200 {
        let mut counts = vec![0.0; x.len()];
        (0..x.len()).for_each(|_| counts[rng.random_range(0..x.len())] += 1.0);
        let (mut sum, mut pos) = ([0.0], [0.0]);
        trimmed_sums(&x, &order, |i| &counts[i..i + 1], &mut sum, &mut pos);
        // n = 9 keeps positions 2..7 of the sorted resample: 5 values.
        let mut resample: Vec<f64> =
            counts.iter().enumerate().flat_map(|(i, &c)| std::iter::repeat_n(x[i], c as usize)).collect();
        resample.sort_by(f64::total_cmp);
        let iqm = resample[2..7].iter().sum::<f64>() / 5.0;
        assert!((sum[0] / 5.0 - iqm).abs() < 1e-12, "{counts:?}: {} vs {iqm}", sum[0] / 5.0);
    }
}

#[test]
fn selection_keys_order_as_total_cmp_and_round_trip() {
    let v = [f64::NEG_INFINITY, -3.5, -0.0, 0.0, 1e-300, 2.0, f64::INFINITY, f64::NAN];
    for a in v {
        assert_eq!(from_total_key(total_key(a)).to_bits(), a.to_bits());
        for b in v {
            assert_eq!(total_key(a).cmp(&total_key(b)), a.total_cmp(&b), "{a} vs {b}");
        }
    }
}
