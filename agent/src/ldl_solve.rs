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
#[derive(Debug, Default, Clone)]
pub struct LdlSolve {
    n: usize,
    /// `perm[i]`: the unknown at position `i` of the factors.
    perm: Vec<u32>,
    /// `scale[perm[i]]` at position `i`.
    scale: Vec<f64>,
    col_ptr: Vec<u32>,
    col_idx: Vec<u32>,
    col_val: Vec<f64>,
    row_ptr: Vec<u32>,
    row_idx: Vec<u32>,
    row_val: Vec<f64>,
    /// Per column entry of `L`: its position in the row layout.
    to_row: Vec<u32>,
    dinv: Vec<f64>,
    work: Vec<f64>,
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
            && self.col_ptr.len() == n + 1
            && self.col_idx.len() == l.rowval.len()
            && self
                .col_ptr
                .iter()
                .zip(&l.colptr)
                .all(|(&a, &b)| a as usize == b)
            && self
                .col_idx
                .iter()
                .zip(&l.rowval)
                .all(|(&a, &b)| a as usize == b)
            && self
                .perm
                .iter()
                .zip(&f.perm)
                .all(|(&a, &b)| a as usize == b);
        if !same {
            self.build_pattern(f);
        }
        for (k, &v) in l.nzval.iter().enumerate() {
            self.col_val[k] = v;
            self.row_val[self.to_row[k] as usize] = v;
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
        self.col_ptr = l.colptr.iter().map(|&p| p as u32).collect();
        self.col_idx = l.rowval.iter().map(|&i| i as u32).collect();
        self.col_val = vec![0.0; nnz];
        let mut next = vec![0u32; n + 1];
        for &i in &l.rowval {
            next[i + 1] += 1;
        }
        for i in 0..n {
            next[i + 1] += next[i];
        }
        self.row_ptr = next.clone();
        self.row_idx = vec![0; nnz];
        self.row_val = vec![0.0; nnz];
        self.to_row = vec![0; nnz];
        for j in 0..n {
            for k in l.colptr[j]..l.colptr[j + 1] {
                let i = l.rowval[k];
                let at = next[i];
                next[i] += 1;
                self.row_idx[at as usize] = j as u32;
                self.to_row[k] = at;
            }
        }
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
        for i in 0..n {
            let (a, b) = (self.row_ptr[i] as usize, self.row_ptr[i + 1] as usize);
            let s = dot(&self.row_idx[a..b], &self.row_val[a..b], w);
            w[i] -= s;
        }
        // D (L + I)ᵀ x = y from the last unknown: x_i = y_i / d_i − Σ_{j>i} L_ji x_j.
        for i in (0..n).rev() {
            let (a, b) = (self.col_ptr[i] as usize, self.col_ptr[i + 1] as usize);
            let s = dot(&self.col_idx[a..b], &self.col_val[a..b], w);
            w[i] = w[i] * self.dinv[i] - s;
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
