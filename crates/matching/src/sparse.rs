//! The sparse solver behind [`optimal_assignment`] (see the crate docs for the method).

use rayon::prelude::*;

use crate::auction::{Auction, Graph};
use crate::kdtree::{dist2, KdTree};
use crate::{
    check_inputs, sum_f64, to_f64, Assignment, AssignmentOptions, AssignmentStats, MatchError,
};

fn mean(p: &[[f64; 3]]) -> [f64; 3] {
    let n = p.len() as f64;
    let s = |a: usize| sum_f64(p.iter().map(|q| q[a])) / n;
    [s(0), s(1), s(2)]
}

/// Morton (Z-order) code of a point quantised to 21 bits per axis in `[lo, lo + span]`.
fn morton(p: &[f64; 3], lo: &[f64; 3], span: f64) -> u64 {
    let mut code = 0u64;
    let q = |a: usize| (((p[a] - lo[a]) / span).clamp(0.0, 1.0) * 2_097_151.0) as u64;
    let (x, y, z) = (q(0), q(1), q(2));
    for bit in 0..21 {
        code |= ((x >> bit) & 1) << (3 * bit)
            | ((y >> bit) & 1) << (3 * bit + 1)
            | ((z >> bit) & 1) << (3 * bit + 2);
    }
    code
}

/// The Morton orders of `a` and `b` over their common bounding box. Pairing the k-th
/// point of one with the k-th of the other is a perfect matching of short edges, which
/// keeps the candidate graph feasible; solving in these orders keeps memory access local.
fn morton_orders(a: &[[f64; 3]], b: &[[f64; 3]]) -> (Vec<u32>, Vec<u32>) {
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for p in a.iter().chain(b) {
        for d in 0..3 {
            lo[d] = lo[d].min(p[d]);
            hi[d] = hi[d].max(p[d]);
        }
    }
    let span = (0..3)
        .map(|d| hi[d] - lo[d])
        .fold(f64::MIN_POSITIVE, f64::max);
    let order = |p: &[[f64; 3]]| {
        let codes: Vec<u64> = p.par_iter().map(|q| morton(q, &lo, span)).collect();
        let mut idx: Vec<u32> = (0..p.len() as u32).collect();
        idx.par_sort_unstable_by_key(|&i| (codes[i as usize], i));
        idx
    };
    (order(a), order(b))
}

fn build_graph(rows: &[Vec<u32>], a: &[[f64; 3]], b: &[[f64; 3]]) -> Graph {
    let mut off = Vec::with_capacity(rows.len() + 1);
    off.push(0);
    for r in rows {
        off.push(off[off.len() - 1] + r.len());
    }
    let col: Vec<u32> = rows.iter().flatten().copied().collect();
    let cost: Vec<f64> = rows
        .par_iter()
        .enumerate()
        .flat_map_iter(|(i, r)| r.iter().map(move |&j| dist2(&a[i], &b[j as usize])))
        .collect();
    Graph { off, col, cost }
}

/// See `bid_budget` in [`optimal_assignment`].
const BIDS_PER_ROW: u64 = 50;

/// Columns the certificate looks at per row (the best ones are added as candidates when
/// they are missing).
const CERT_K: usize = 4;

/// The minimum-cost one-to-one assignment between two clouds of equal size under squared
/// Euclidean distance, with a certificate (see the crate docs). `from[i] ↦
/// to[target_of[i]]`. Errors name the problem: an empty cloud, different sizes, a
/// non-finite coordinate or an invalid option.
pub fn optimal_assignment(
    from: &[[f32; 3]],
    to: &[[f32; 3]],
    opts: &AssignmentOptions,
) -> Result<Assignment, MatchError> {
    check_inputs(from, to)?;
    opts.validate()?;
    let n = from.len();
    let (a, b) = (to_f64(from), to_f64(to));
    if n == 1 {
        let cost = dist2(&a[0], &b[0]);
        return Ok(Assignment {
            target_of: vec![0],
            cost,
            gap_bound: 0.0,
            lower_bound: cost,
            stats: AssignmentStats::default(),
        });
    }
    // The mean displacement: removing it changes no assignment's rank (§ crate docs).
    let (ma, mb) = (mean(&a), mean(&b));
    let t = [mb[0] - ma[0], mb[1] - ma[1], mb[2] - ma[2]];
    let shifted: Vec<[f64; 3]> = a
        .iter()
        .map(|p| [p[0] + t[0], p[1] + t[1], p[2] + t[2]])
        .collect();
    // Solve in Morton order (row r is from[oa[r]], column c is to[ob[c]]).
    let (oa, ob) = morton_orders(&shifted, &b);
    let pick = |p: &[[f64; 3]], o: &[u32]| o.iter().map(|&i| p[i as usize]).collect::<Vec<_>>();
    let cl = Clouds {
        a: pick(&a, &oa),
        b: pick(&b, &ob),
        t,
        shifted: pick(&shifted, &oa),
    };
    let (a, b, shifted) = (&cl.a, &cl.b, &cl.shifted);
    let mut tree = KdTree::new(b);
    let k = opts.k.clamp(2, n);
    let mut rows: Vec<Vec<u32>> = shifted
        .par_iter()
        .enumerate()
        .map_init(Vec::new, |buf, (i, q)| {
            tree.k_best(q, k, buf);
            let mut r: Vec<u32> = buf.iter().map(|e| e.1).collect();
            // The Morton pairing edge (row i to column i in these orders).
            if !r.contains(&(i as u32)) {
                r.push(i as u32);
            }
            r
        })
        .collect();
    let mut g = build_graph(&rows, a, b);

    // Prices of the mean displacement: c_ij − 2t·b_j = ‖a_i + t − b_j‖² + (row constant).
    let mut prices: Vec<f64> = b.iter().map(|q| -2.0 * dot(&t, q)).collect();
    let pmin = prices.iter().copied().fold(f64::INFINITY, f64::min);
    prices.iter_mut().for_each(|p| *p -= pmin);

    // ε starts at a fraction of the typical spread of a row's candidate values.
    let spread = sum_f64((0..n).map(|i| {
        let vals = g.row(i).map(|e| g.cost[e] + prices[g.col[e] as usize]);
        let (lo, hi) = vals.fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
            (l.min(v), h.max(v))
        });
        hi - lo
    })) / n as f64;
    let eps0 = (spread / 4.0).max(f64::MIN_POSITIVE);
    let mut eps = eps0;
    // Bids per phase before the rows still free are finished by shortest augmenting
    // paths: well above what a phase takes without a price war (at most about 12 per row
    // on 100,000 unrelated points, 2–3 on average), so only price wars switch; a search
    // late in a phase, with few free columns left, can scan much of the graph.
    let bid_budget = BIDS_PER_ROW * n as u64 + 1000;
    let mut sap = crate::auction::Sap::default();
    let mut auc = Auction::new(prices);
    let mut stats = AssignmentStats::default();
    let mut free: Vec<u32> = (0..n as u32).collect();
    let mut searching = true;
    let mut final_rounds = 0;
    let cert = loop {
        auc.run(&g, eps, free, bid_budget, &mut sap)?;
        stats.phases += 1;
        let costs: Vec<f64> = (0..n)
            .into_par_iter()
            .map(|i| dist2(&a[i], &b[auc.target[i] as usize]))
            .collect();
        let cost = sum_f64(costs);
        let floor = price_floor(&auc.prices);
        // Half the tolerance for n·ε leaves room for rounding and violations.
        let last = !(n as f64 * eps > 0.5 * opts.rel_tol * cost && eps > floor);
        // The certificate, with duals over all columns: at the final ε, and during the
        // scaling while it still finds missing candidate edges (cheap to add while ε is
        // large).
        if !last && !searching {
            eps = (eps / opts.scaling).max(floor);
            free = auc.rows_violating(&g, eps);
            continue;
        }
        stats.rounds += 1;
        let cert = certify(&mut tree, &cl, &auc.prices, &auc.target, eps);
        // Rows with a column outside the candidates that beats ε-complementary slackness.
        let mut worst = 0.0f64;
        let violating: Vec<(usize, Vec<u32>)> = cert
            .better
            .iter()
            .enumerate()
            .filter_map(|(i, m)| {
                let cols: Vec<u32> = m
                    .iter()
                    .filter(|&&(j, margin)| margin > eps && !rows[i].contains(&j))
                    .map(|e| {
                        worst = worst.max(e.1);
                        e.0
                    })
                    .collect();
                (!cols.is_empty()).then_some((i, cols))
            })
            .collect();
        if last {
            final_rounds += 1;
            if violating.is_empty()
                || cert.gap <= opts.rel_tol * cert.cost
                || final_rounds >= opts.max_rounds
            {
                break cert;
            }
        }
        searching = violating.len() * 1000 > n;
        // Add the missing edges and free their rows. Mid-scaling, scaling goes on; at the
        // final ε it restarts at a larger ε (every other row still satisfies ε-CS for any
        // larger ε, so those phases are warm).
        let mut redo = Vec::with_capacity(violating.len());
        for (i, cols) in violating {
            stats.added_edges += cols.len();
            rows[i].extend(cols);
            auc.unassign(i);
            redo.push(i as u32);
        }
        g = build_graph(&rows, a, b);
        if last {
            free = redo;
            // Three quarters of the way back (in log scale) to the largest violation: the
            // freed rows need large price moves, which small ε makes slow, but a full
            // restart from the violation repeats most phases (measured: 0.5–0.75 best).
            eps = (eps * (worst.min(eps0) / eps).powf(0.75)).max(eps);
        } else {
            eps = (eps / opts.scaling).max(floor);
            free = auc.rows_violating(&g, eps);
        }
    };
    stats.candidate_edges = g.edges();
    stats.bids = auc.bids;
    stats.augmented = auc.augmented;
    stats.epsilon = eps;
    let mut target_of = vec![0usize; n];
    for (r, &c) in auc.target.iter().enumerate() {
        target_of[oa[r] as usize] = ob[c as usize] as usize;
    }
    Ok(Assignment {
        target_of,
        cost: cert.cost,
        gap_bound: cert.gap,
        lower_bound: cert.cost - cert.gap,
        stats,
    })
}

/// The smallest ε that f64 prices of this size still resolve.
fn price_floor(prices: &[f64]) -> f64 {
    let pmax = prices.iter().fold(0.0f64, |m, p| m.max(p.abs()));
    64.0 * f64::EPSILON * pmax
}

struct Certificate {
    cost: f64,
    gap: f64,
    /// Per row: (column, by how much it beats the assigned one), for the columns among the
    /// row's best few that beat it by more than rounding.
    better: Vec<Vec<(u32, f64)>>,
}

/// The dual certificate for the current assignment and prices p.
///
/// u_i is a lower bound on min over *all* j of (c_ij + p_j), found by the kd-tree in
/// shifted coordinates: c_ij + p_j = ‖a_i + t − b_j‖² + w_j − r_i with the centred
/// prices w_j = p_j + 2t·b_j and the row constant r_i = 2t·a_i + |t|², which keeps the
/// tree's bounds tight when the cloud moves as a whole. The tree's minimum is exact over
/// its f64 values (its box bounds are monotone in rounding); each f64 value, and r_i, is
/// within 32u(|value| + max|w| + |q|² + max|b|² + |a_i|² + |t|² + |r_i|) of the real one
/// (u the unit roundoff), which `delta` subtracts. Then (u, −p) is dual feasible and
/// gap = Σ_i (c_iσ(i) + p_σ(i) − u_i) bounds cost − optimum, rounding of the assigned
/// values (8u(|c + p| + max|p|)) and of the sums included.
///
/// The search only looks for columns that beat the assigned one by more than `tol`: when
/// it finds none, u_i = c_iσ(i) + p_σ(i) − tol (less rounding), so rows that satisfy
/// `tol`-complementary slackness over all columns add at most `tol` to the gap, and the
/// search prunes almost everything.
fn certify(
    tree: &mut KdTree,
    cl: &Clouds,
    prices: &[f64],
    target: &[u32],
    tol: f64,
) -> Certificate {
    let u = f64::EPSILON / 2.0;
    let t = cl.t;
    let w: Vec<f64> =
        cl.b.iter()
            .zip(prices)
            .map(|(q, p)| p + 2.0 * dot(&t, q))
            .collect();
    tree.set_weights(&w);
    let tree = &*tree;
    let maxabs = |v: &[f64]| v.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    let (pmax, wmax) = (maxabs(prices), maxabs(&w));
    let bmax2 = cl.b.iter().fold(0.0f64, |m, q| m.max(dot(q, q)));
    let t2 = dot(&t, &t);
    // Per row: the assigned cost, the slack bound and the better columns.
    type Row = (f64, f64, Vec<(u32, f64)>);
    let per_row: Vec<Row> = (0..cl.a.len())
        .into_par_iter()
        .map_init(Vec::new, |buf, i| {
            let j = target[i] as usize;
            let value = |j: usize| dist2(&cl.a[i], &cl.b[j]) + prices[j];
            let c = dist2(&cl.a[i], &cl.b[j]);
            let assigned = c + prices[j];
            let q = &cl.shifted[i];
            let r = 2.0 * dot(&t, &cl.a[i]) + t2;
            let limit = assigned + r - tol;
            tree.k_best_below(q, CERT_K, limit, buf);
            let tree_min = buf.first().map_or(limit, |e| e.0);
            let a2 = dot(&cl.a[i], &cl.a[i]);
            let delta = 32.0 * u * (tree_min.abs() + wmax + dot(q, q) + bmax2 + a2 + t2 + r.abs());
            let assigned_err = 8.0 * u * (assigned.abs() + pmax);
            let lower = (tree_min - r - delta).min(assigned - assigned_err);
            let slack = assigned + assigned_err - lower;
            let better: Vec<(u32, f64)> = buf
                .iter()
                .filter(|e| e.1 as usize != j)
                .map(|e| (e.1, assigned - value(e.1 as usize)))
                .filter(|e| e.1 > 2.0 * assigned_err)
                .collect();
            (c, slack, better)
        })
        .collect();
    let cost = sum_f64(per_row.iter().map(|r| r.0));
    let gap_raw = sum_f64(per_row.iter().map(|r| r.1));
    // Compensated sums of n non-negative terms: relative error below 4u; the cost's own
    // rounding (5u per term) is covered by 8u·cost.
    let gap = gap_raw * (1.0 + 4.0 * u) + 8.0 * u * cost;
    let better = per_row.into_iter().map(|r| r.2).collect();
    Certificate { cost, gap, better }
}

fn dot(x: &[f64; 3], y: &[f64; 3]) -> f64 {
    x[0] * y[0] + x[1] * y[1] + x[2] * y[2]
}

/// The two clouds in f64, the mean displacement t and the shifted sources a_i + t.
struct Clouds {
    a: Vec<[f64; 3]>,
    b: Vec<[f64; 3]>,
    t: [f64; 3],
    shifted: Vec<[f64; 3]>,
}
