//! Optimal assignment of robots to formation slots: the Hungarian (Kuhn–Munkres) method in
//! its O(n³) shortest-augmenting-path form, and the CAPT cost matrix it is usually fed.

use thiserror::Error;

/// Why an assignment problem was rejected.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum AssignmentError {
    /// The cost slice is not `n × n`.
    #[error("cost matrix has {len} entries, expected {n}×{n}")]
    WrongLength {
        /// Entries given.
        len: usize,
        /// The side of the square matrix asked for.
        n: usize,
    },
    /// A cost is NaN or infinite (a forbidden pairing must be given a large finite cost).
    #[error("cost of row {row}, column {column} is not finite: {value}")]
    NonFinite {
        /// The row (robot) of the offending entry.
        row: usize,
        /// The column (slot) of the offending entry.
        column: usize,
        /// The offending value.
        value: f64,
    },
    /// The costs are so large that the dual potentials, sums of up to `n + 1` cost
    /// differences, could overflow to infinity and corrupt the search.
    #[error("costs of magnitude {magnitude} are too large for an assignment of size {n}")]
    TooLarge {
        /// The largest `|cost|`.
        magnitude: f64,
        /// The side of the matrix.
        n: usize,
    },
}

/// The permutation `assign` (row `i` gets column `assign[i]`) minimising
/// `Σᵢ cost[i·n + assign[i]]`, for the row-major `n × n` matrix `cost`.
///
/// The classic O(n³) method: rows are added one at a time, and each is placed by a
/// Dijkstra-like search for the shortest augmenting path over reduced costs
/// `cost − u − v`, the dual potentials keeping every reduced cost non-negative.
///
/// Deterministic: the same input gives the same permutation. Columns are scanned in
/// increasing order and only a strictly smaller reduced cost replaces the current choice,
/// so ties go to the lowest column index; a constant matrix (or any `aᵢ + bⱼ` matrix, for
/// which every permutation ties) returns the identity. Among several optimal
/// permutations of a general matrix, which one is returned is fixed but not otherwise
/// specified (it need not be the lexicographically smallest). `n = 0` gives an empty
/// permutation. Allocates O(n) scratch per call.
pub fn min_cost_assignment(cost: &[f64], n: usize) -> Result<Vec<usize>, AssignmentError> {
    if n.checked_mul(n) != Some(cost.len()) {
        return Err(AssignmentError::WrongLength { len: cost.len(), n });
    }
    let mut magnitude: f64 = 0.0;
    for (k, &c) in cost.iter().enumerate() {
        if !c.is_finite() {
            return Err(AssignmentError::NonFinite { row: k / n, column: k % n, value: c });
        }
        magnitude = magnitude.max(c.abs());
    }
    // Each potential is bounded by a sum of at most n + 1 reduced-cost steps, each at most
    // twice the largest |cost|; this margin keeps every intermediate finite.
    let too_large = AssignmentError::TooLarge { magnitude, n };
    if !(magnitude * 4.0 * (n as f64 + 1.0)).is_finite() {
        return Err(too_large);
    }
    // 1-based rows and columns; column 0 is the virtual column holding the row being added.
    let mut u = vec![0.0; n + 1];
    let mut v = vec![0.0; n + 1];
    let mut owner = vec![0usize; n + 1]; // owner[j]: row matched to column j (0: none)
    let mut way = vec![0usize; n + 1]; // way[j]: previous column on the shortest path to j
    let mut minv = vec![0.0; n + 1];
    let mut used = vec![false; n + 1];
    for i in 1..=n {
        owner[0] = i;
        let mut j0 = 0;
        minv.fill(f64::INFINITY);
        used.fill(false);
        loop {
            used[j0] = true;
            let i0 = owner[j0];
            let row = &cost[(i0 - 1) * n..i0 * n];
            let mut delta = f64::INFINITY;
            let mut j1 = 0;
            for j in 1..=n {
                if used[j] {
                    continue;
                }
                let reduced = row[j - 1] - u[i0] - v[j];
                if reduced < minv[j] {
                    minv[j] = reduced;
                    way[j] = j0;
                }
                if minv[j] < delta {
                    delta = minv[j];
                    j1 = j;
                }
            }
            // Unreachable with finite potentials (some unused column always has a finite
            // reduced cost), but never loop forever on a numerical surprise.
            if j1 == 0 {
                return Err(too_large);
            }
            for j in 0..=n {
                if used[j] {
                    u[owner[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if owner[j0] == 0 {
                break;
            }
        }
        // Flip the augmenting path back to the virtual column.
        while j0 != 0 {
            let prev = way[j0];
            owner[j0] = owner[prev];
            j0 = prev;
        }
    }
    let mut assign = vec![0; n];
    for j in 1..=n {
        assign[owner[j] - 1] = j - 1;
    }
    Ok(assign)
}

/// The row-major `from.len() × to.len()` matrix of squared Euclidean distances,
/// `cost[i·to.len() + j] = ‖to[j] − from[i]‖²` (square when the counts match, as
/// [`min_cost_assignment`] needs).
///
/// This is CAPT's cost (Turpin, Michael and Kumar, "Concurrent assignment and planning of
/// trajectories for multiple robots", IJRR 2014): minimising the *sum of squared*
/// distances, rather than of distances, is what guarantees that robots moving
/// synchronously along straight lines to their assigned goals (all starting and arriving
/// together) never come closer than their start and goal separations allow.
#[must_use]
pub fn capt_cost(from: &[(f64, f64)], to: &[(f64, f64)]) -> Vec<f64> {
    let mut cost = Vec::with_capacity(from.len() * to.len());
    for &(fx, fy) in from {
        for &(tx, ty) in to {
            let (dx, dy) = (tx - fx, ty - fy);
            cost.push(dx * dx + dy * dy);
        }
    }
    cost
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn total(cost: &[f64], n: usize, assign: &[usize]) -> f64 {
        assign.iter().enumerate().map(|(i, &j)| cost[i * n + j]).sum()
    }

    fn is_permutation(assign: &[usize]) -> bool {
        let mut seen = vec![false; assign.len()];
        assign.iter().all(|&j| j < seen.len() && !std::mem::replace(&mut seen[j], true))
    }

    /// Every permutation of `0..n`, by Heap's algorithm.
    fn permutations(n: usize) -> Vec<Vec<usize>> {
        fn heap(k: usize, a: &mut Vec<usize>, out: &mut Vec<Vec<usize>>) {
            if k <= 1 {
                out.push(a.clone());
                return;
            }
            for i in 0..k {
                heap(k - 1, a, out);
                a.swap(if k.is_multiple_of(2) { i } else { 0 }, k - 1);
            }
        }
        let mut out = Vec::new();
        heap(n, &mut (0..n).collect(), &mut out);
        out
    }

    /// A tiny deterministic generator, so the large test needs no seed plumbing.
    fn splitmix(state: &mut u64) -> f64 {
        *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = *state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }

    #[test]
    fn small_hand_cases() {
        assert_eq!(min_cost_assignment(&[1.0, 2.0, 2.0, 1.0], 2).unwrap(), [0, 1]);
        assert_eq!(min_cost_assignment(&[3.0, 1.0, 1.0, 3.0], 2).unwrap(), [1, 0]);
        // Every row prefers column 0; the greedy row-by-row choice costs 1 + 4 + 9 = 14,
        // the unique optimum 3 + 4 + 1 = 8.
        let c = [1.0, 2.0, 3.0, 1.0, 4.0, 6.0, 1.0, 7.0, 9.0];
        let a = min_cost_assignment(&c, 3).unwrap();
        assert_eq!(a, [2, 1, 0]);
        assert_eq!(total(&c, 3, &a), 8.0);
        let c = [4.0, 1.0, 3.0, 2.0, 0.0, 5.0, 3.0, 2.0, 2.0];
        assert_eq!(min_cost_assignment(&c, 3).unwrap(), [1, 0, 2]);
        // Negative costs are fine: maximising a profit is minimising its negation.
        let c = [-1.0, -5.0, -7.0, -2.0];
        assert_eq!(min_cost_assignment(&c, 2).unwrap(), [1, 0]);
    }

    #[test]
    fn ties_give_the_identity() {
        for n in 1..8 {
            let identity: Vec<usize> = (0..n).collect();
            assert_eq!(min_cost_assignment(&vec![2.5; n * n], n).unwrap(), identity);
            // cᵢⱼ = aᵢ + bⱼ: every permutation costs the same.
            let c: Vec<f64> = (0..n * n).map(|k| ((k / n) * 3 + (k % n) * 7) as f64).collect();
            assert_eq!(min_cost_assignment(&c, n).unwrap(), identity);
        }
    }

    #[test]
    fn errors_and_empty() {
        assert_eq!(min_cost_assignment(&[], 0).unwrap(), Vec::<usize>::new());
        assert_eq!(min_cost_assignment(&[7.0], 1).unwrap(), [0]);
        assert_eq!(min_cost_assignment(&[1.0; 5], 2), Err(AssignmentError::WrongLength { len: 5, n: 2 }));
        assert!(matches!(min_cost_assignment(&[1.0], 0), Err(AssignmentError::WrongLength { .. })));
        let mut c = vec![0.0; 9];
        c[5] = f64::INFINITY;
        assert!(matches!(
            min_cost_assignment(&c, 3),
            Err(AssignmentError::NonFinite { row: 1, column: 2, value }) if value == f64::INFINITY
        ));
        c[5] = 0.0;
        c[6] = f64::NAN;
        assert!(matches!(
            min_cost_assignment(&c, 3),
            Err(AssignmentError::NonFinite { row: 2, column: 0, .. })
        ));
        let c = [f64::MAX, 0.0, 0.0, -f64::MAX];
        assert!(matches!(min_cost_assignment(&c, 2), Err(AssignmentError::TooLarge { n: 2, .. })));
    }

    #[test]
    fn capt_cost_and_uncrossed_paths() {
        let from = [(0.0, 0.0), (1.0, 0.0)];
        let to = [(1.0, 1.0), (0.0, 1.0), (3.0, 4.0)];
        assert_eq!(capt_cost(&from, &to), [2.0, 1.0, 25.0, 1.0, 2.0, 20.0]);
        // Squared distances pick the two parallel paths, not the crossing pair.
        let c = capt_cost(&from, &to[..2]);
        assert_eq!(min_cost_assignment(&c, 2).unwrap(), [1, 0]);
    }

    #[test]
    fn large_random_is_fast_and_two_opt_optimal() {
        let n = 200;
        let mut s = 42;
        let c: Vec<f64> = (0..n * n).map(|_| splitmix(&mut s) * 100.0).collect();
        let a = min_cost_assignment(&c, n).unwrap();
        assert!(is_permutation(&a));
        assert_eq!(a, min_cost_assignment(&c, n).unwrap());
        // A necessary condition for optimality: no swap of two rows' columns helps.
        for i in 0..n {
            for k in i + 1..n {
                let now = c[i * n + a[i]] + c[k * n + a[k]];
                let swapped = c[i * n + a[k]] + c[k * n + a[i]];
                assert!(now <= swapped + 1e-9, "swap {i},{k} improves {now} -> {swapped}");
            }
        }
        // And it is no worse than the identity.
        let identity: Vec<usize> = (0..n).collect();
        assert!(total(&c, n, &a) <= total(&c, n, &identity));
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(128))]

        /// The optimum matches a brute-force search over every permutation.
        #[test]
        fn matches_brute_force(
            n in 1usize..=6, raw in prop::collection::vec(-10.0f64..10.0, 36), int in any::<bool>(),
        ) {
            // Integer costs make exact ties common, exercising the tie-breaking paths.
            let c: Vec<f64> = raw[..n * n].iter().map(|&x| if int { x.round() } else { x }).collect();
            let a = min_cost_assignment(&c, n).unwrap();
            prop_assert!(is_permutation(&a));
            prop_assert_eq!(&a, &min_cost_assignment(&c, n).unwrap());
            let best = permutations(n).iter().map(|p| total(&c, n, p)).fold(f64::INFINITY, f64::min);
            prop_assert!((total(&c, n, &a) - best).abs() <= 1e-9, "{} vs {}", total(&c, n, &a), best);
        }
    }
}
