//! Back-substitution with the `LDLᵀ` factors of a QDLDL factorization, laid out for the
//! solve rather than for the factorization.
//!
//! QDLDL's own solve runs the forward substitution by columns (scatters into `x`) and the
//! backward one as one dot product per column with a single accumulator. Its columns are
//! short (eight entries for the satellites' KKT matrices), so both loops are bound by
//! dependent adds and indirect stores rather than by the multiplications. Here both
//! substitutions are gathers (the forward one reads `L` by rows), each dot product runs
//! four independent sums, indices are 32-bit, and the permutation and a diagonal scaling
//! of the system are fused into the first and last pass.

use clarabel::qdldl::QDLDLFactorisation;

/// `L` by rows and by columns (unit diagonal not stored), `D⁻¹`, and the permutation with
/// the scaling folded in, all in the factorization's (permuted) order.
///
/// The rows (forward) and columns (backward) are stored and visited level by level of
/// their dependency graph rather than in index order: consecutive unknowns of one level
/// never depend on each other, so the processor overlaps their dot products instead of
/// waiting for each result before the next gather. Each unknown is still computed by the
/// same operations in the same order, so the result is bit for bit the index-order one.
#[derive(Debug, Default, Clone)]
pub struct LdlSolve {
    n: usize,
    /// `perm[i]`: the unknown at position `i` of the factors.
    perm: Vec<u32>,
    /// `scale[perm[i]]` at position `i`.
    scale: Vec<f64>,
    /// Column pattern of the last load, to recognise a repeated pattern.
    col_ptr: Vec<usize>,
    col_idx: Vec<usize>,
    fwd: Schedule,
    bwd: Schedule,
    /// Per entry of the forward and backward layouts: its index among `L`'s column
    /// entries (the values are gathered in layout order: about half the time of scattering
    /// them, which was a quarter of a refactorization).
    from_fwd: Vec<u32>,
    from_bwd: Vec<u32>,
    dinv: Vec<f64>,
    work: Vec<f64>,
}

/// One substitution's dot products in visiting order: `at[k]` is the unknown the `k`-th
/// product updates, from the entries `ptr[k]..ptr[k + 1]`.
#[derive(Debug, Default, Clone)]
struct Schedule {
    at: Vec<u32>,
    ptr: Vec<u32>,
    idx: Vec<u32>,
    val: Vec<f64>,
}

impl Schedule {
    /// Lay out `lists[i]` (the unknowns that unknown `i` reads, with their entries of `L`)
    /// in the order of `order`; also returns, per position, the entry of `L` it holds.
    fn build(order: &[u32], lists: &[Vec<(u32, u32)>]) -> (Self, Vec<u32>) {
        let nnz: usize = lists.iter().map(Vec::len).sum();
        let mut s = Schedule {
            at: order.to_vec(),
            ptr: Vec::with_capacity(order.len() + 1),
            idx: Vec::with_capacity(nnz),
            val: vec![0.0; nnz],
        };
        let mut from = Vec::with_capacity(nnz);
        s.ptr.push(0);
        for &i in order {
            for &(j, e) in &lists[i as usize] {
                s.idx.push(j);
                from.push(e);
            }
            s.ptr.push(s.idx.len() as u32);
        }
        (s, from)
    }
}

/// Unknowns ordered by level (an unknown's level is one more than the highest level of
/// those it reads), by index within a level.
fn level_order(lists: &[Vec<(u32, u32)>], visit: impl Iterator<Item = usize>) -> Vec<u32> {
    let mut level = vec![0u32; lists.len()];
    for i in visit {
        level[i] = lists[i]
            .iter()
            .map(|&(j, _)| level[j as usize] + 1)
            .max()
            .unwrap_or(0);
    }
    let mut order: Vec<u32> = (0..lists.len() as u32).collect();
    order.sort_by_key(|&i| (level[i as usize], i));
    order
}

impl LdlSolve {
    /// Take the pattern, values and permutation of `f`, which factors `S K S` with
    /// `S = diag(scale)`: [`LdlSolve::solve`] then solves with `K` itself. A
    /// factorization with the pattern of the last one only copies values.
    pub fn load(&mut self, f: &QDLDLFactorisation<f64>, scale: &[f64]) {
        let n = f.Dinv.len();
        assert_eq!(scale.len(), n, "one scale per unknown");
        let l = &f.L;
        let same = self.n == n
            && self.col_ptr == l.colptr
            && self.col_idx == l.rowval
            && self
                .perm
                .iter()
                .zip(&f.perm)
                .all(|(&a, &b)| a as usize == b);
        if !same {
            self.build_pattern(f);
        }
        for (d, &k) in self.fwd.val.iter_mut().zip(&self.from_fwd) {
            *d = l.nzval[k as usize];
        }
        for (d, &k) in self.bwd.val.iter_mut().zip(&self.from_bwd) {
            *d = l.nzval[k as usize];
        }
        self.dinv.copy_from_slice(&f.Dinv);
        for (s, &p) in self.scale.iter_mut().zip(&self.perm) {
            *s = scale[p as usize];
        }
    }

    fn build_pattern(&mut self, f: &QDLDLFactorisation<f64>) {
        let n = f.Dinv.len();
        let l = &f.L;
        let nnz = l.rowval.len();
        // Positions and indices are stored in 32 bits; the indexed loads of `dot` are
        // unchecked, which every index being below `n` (checked here) makes sound.
        assert!(
            n < u32::MAX as usize && nnz < u32::MAX as usize,
            "factor too large"
        );
        assert!(
            l.rowval.iter().all(|&i| i < n),
            "factor row index out of range"
        );
        assert!(
            f.perm.len() == n && f.perm.iter().all(|&p| p < n),
            "bad permutation"
        );
        self.n = n;
        self.perm = f.perm.iter().map(|&p| p as u32).collect();
        self.scale = vec![0.0; n];
        self.col_ptr = l.colptr.clone();
        self.col_idx = l.rowval.clone();
        // Row i of L (forward) and column i (backward), each as (unknown read, entry),
        // in the order of the factor's own layout, as the index-order loops read them.
        let mut rows: Vec<Vec<(u32, u32)>> = vec![Vec::new(); n];
        let mut cols: Vec<Vec<(u32, u32)>> = vec![Vec::new(); n];
        for j in 0..n {
            for k in l.colptr[j]..l.colptr[j + 1] {
                let i = l.rowval[k];
                rows[i].push((j as u32, k as u32));
                cols[j].push((i as u32, k as u32));
            }
        }
        (self.fwd, self.from_fwd) = Schedule::build(&level_order(&rows, 0..n), &rows);
        (self.bwd, self.from_bwd) = Schedule::build(&level_order(&cols, (0..n).rev()), &cols);
        self.dinv = vec![0.0; n];
        self.work = vec![0.0; n];
    }

    /// `r ← K⁻¹ r`.
    pub fn solve(&mut self, r: &mut [f64]) {
        let n = self.n;
        assert_eq!(r.len(), n, "right-hand side of the factored order");
        let w = &mut self.work;
        for ((wi, &p), &s) in w.iter_mut().zip(&self.perm).zip(&self.scale) {
            *wi = r[p as usize] * s;
        }
        // (L + I) y = b by rows: y_i = b_i − Σ_{j<i} L_ij y_j.
        let f = &self.fwd;
        for (k, &i) in f.at.iter().enumerate() {
            let (a, b) = (f.ptr[k] as usize, f.ptr[k + 1] as usize);
            let s = dot(&f.idx[a..b], &f.val[a..b], w);
            // SAFETY: `at` is a permutation of 0..n (`build_pattern`); `w` has length n.
            unsafe { *w.get_unchecked_mut(i as usize) -= s };
        }
        // D (L + I)ᵀ x = y from the last unknown: x_i = y_i / d_i − Σ_{j>i} L_ji x_j.
        let g = &self.bwd;
        for (k, &i) in g.at.iter().enumerate() {
            let (a, b) = (g.ptr[k] as usize, g.ptr[k + 1] as usize);
            let s = dot(&g.idx[a..b], &g.val[a..b], w);
            let i = i as usize;
            // SAFETY: as above.
            unsafe {
                let wi = w.get_unchecked_mut(i);
                *wi = *wi * *self.dinv.get_unchecked(i) - s;
            }
        }
        for ((wi, &p), &s) in w.iter().zip(&self.perm).zip(&self.scale) {
            r[p as usize] = wi * s;
        }
    }
}

/// `Σ val_k x[idx_k]` in four independent sums.
#[inline(always)]
fn dot(idx: &[u32], val: &[f64], x: &[f64]) -> f64 {
    debug_assert_eq!(idx.len(), val.len());
    let mut acc = [0.0f64; 4];
    let (ic, vc) = (idx.chunks_exact(4), val.chunks_exact(4));
    let (ir, vr) = (ic.remainder(), vc.remainder());
    // SAFETY: every index was checked against `n` when the pattern was built
    // (`build_pattern`), and `solve` checks that its vector has length `n`.
    unsafe {
        for (i, v) in ic.zip(vc) {
            acc[0] += v[0] * *x.get_unchecked(i[0] as usize);
            acc[1] += v[1] * *x.get_unchecked(i[1] as usize);
            acc[2] += v[2] * *x.get_unchecked(i[2] as usize);
            acc[3] += v[3] * *x.get_unchecked(i[3] as usize);
        }
        for (k, (&i, &v)) in ir.iter().zip(vr).enumerate() {
            acc[k] += v * *x.get_unchecked(i as usize);
        }
    }
    (acc[0] + acc[2]) + (acc[1] + acc[3])
}

#[cfg(test)]
mod tests {
    use super::*;
    use clarabel::algebra::CscMatrix;
    use clarabel::qdldl::QDLDLSettingsBuilder;

    /// A random quasi-definite matrix, solved through QDLDL and through the layout here,
    /// before and after a refactorization with new values: the answers agree to round-off.
    #[test]
    fn solve_matches_qdldl_works() {
        let (n1, n2) = (40usize, 17usize);
        let n = n1 + n2;
        let mut seed = 7u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 11) as f64 / (1u64 << 53) as f64) - 0.5
        };
        let mut dense = vec![vec![0.0; n]; n];
        for j in 0..n {
            for row in dense.iter_mut().take(j) {
                if rnd() > 0.3 {
                    row[j] = rnd();
                }
            }
            dense[j][j] = if j < n1 { 4.0 + rnd() } else { -4.0 + rnd() };
        }
        let (mut colptr, mut rowval, mut nzval) = (vec![0], vec![], vec![]);
        for j in 0..n {
            for (i, row) in dense.iter().enumerate().take(j + 1) {
                if row[j] != 0.0 {
                    rowval.push(i);
                    nzval.push(row[j]);
                }
            }
            colptr.push(rowval.len());
        }
        let k = CscMatrix::new(n, n, colptr, rowval, nzval);
        let signs: Vec<i8> = (0..n).map(|j| if j < n1 { 1 } else { -1 }).collect();
        let settings = QDLDLSettingsBuilder::default()
            .Dsigns(signs)
            .build()
            .unwrap();
        let mut f = QDLDLFactorisation::new(&k, Some(settings)).unwrap();
        let scale: Vec<f64> = (0..n).map(|_| 1.5 + rnd()).collect();
        let b: Vec<f64> = (0..n).map(|_| rnd()).collect();
        let mut fast = LdlSolve::default();
        for round in 0..2 {
            if round == 1 {
                let vals: Vec<f64> = k.nzval.iter().map(|v| v * 1.25).collect();
                f.update_values(&(0..vals.len()).collect::<Vec<_>>(), &vals);
                f.refactor().unwrap();
            }
            fast.load(&f, &scale);
            // Reference: S K⁻¹ S b through QDLDL.
            let mut want: Vec<f64> = b.iter().zip(&scale).map(|(v, s)| v * s).collect();
            f.solve(&mut want);
            want.iter_mut().zip(&scale).for_each(|(v, s)| *v *= s);
            let mut got = b.clone();
            fast.solve(&mut got);
            let size = want.iter().fold(0.0f64, |a, v| a.max(v.abs()));
            let err = got
                .iter()
                .zip(&want)
                .fold(0.0f64, |a, (g, w)| a.max((g - w).abs()));
            assert!(
                err <= 1e-13 * size,
                "round {round}: differs by {err} of {size}"
            );
        }
    }
}
