//! Sparse matrices as coordinate triplets, converted to CSC at the solver boundary.

use clarabel::algebra::CscMatrix;

/// A sparse matrix under construction: `(row, col, value)` triplets, duplicates summed.
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct Triplets {
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
    /// Row indices.
    pub i: Vec<usize>,
    /// Column indices.
    pub j: Vec<usize>,
    /// Values.
    pub v: Vec<f64>,
}

impl Triplets {
    /// Empty `rows × cols` matrix.
    pub fn new(rows: usize, cols: usize) -> Self {
        Self {
            rows,
            cols,
            ..Default::default()
        }
    }

    /// Add `v` at `(i, j)`. Explicit zeros are kept so a sparsity pattern stays fixed.
    #[inline]
    pub fn push(&mut self, i: usize, j: usize, v: f64) {
        debug_assert!(
            i < self.rows && j < self.cols,
            "({i},{j}) outside {}x{}",
            self.rows,
            self.cols
        );
        self.i.push(i);
        self.j.push(j);
        self.v.push(v);
    }

    /// Add `v` at `(i, j)` while the row count is still growing (no bounds check).
    #[inline]
    pub fn push_unchecked(&mut self, i: usize, j: usize, v: f64) {
        self.i.push(i);
        self.j.push(j);
        self.v.push(v);
    }

    /// Add a symmetric pair for `i != j`, or a diagonal entry; only the upper triangle is
    /// stored, which is what Clarabel and QDLDL take.
    #[inline]
    pub fn push_sym_upper(&mut self, i: usize, j: usize, v: f64) {
        if i <= j {
            self.push(i, j, v);
        } else {
            self.push(j, i, v);
        }
    }

    /// Append all entries of `other`, shifted by `(di, dj)`.
    pub fn extend_shifted(&mut self, other: &Triplets, di: usize, dj: usize) {
        for k in 0..other.v.len() {
            self.push(other.i[k] + di, other.j[k] + dj, other.v[k]);
        }
    }

    /// Compressed-column form with duplicates summed (zeros kept): each column's entries
    /// sorted by row, duplicates summed in input order.
    pub fn to_csc(&self) -> CscMatrix<f64> {
        CscCache::default().to_csc(self)
    }

    /// `y += A x` where only the upper triangle of a symmetric A is stored.
    pub fn sym_upper_mul_add(&self, x: &[f64], y: &mut [f64]) {
        for k in 0..self.v.len() {
            let (i, j, v) = (self.i[k], self.j[k], self.v[k]);
            y[i] += v * x[j];
            if i != j {
                y[j] += v * x[i];
            }
        }
    }
}

/// [`Triplets::to_csc`] for a sequence of matrices with one pattern (the same `(i, j)`
/// in the same order): the sort and merge are done when the pattern changes, and each
/// conversion only places and sums the values, in the order `to_csc` sums them.
#[derive(Debug, Clone, Default)]
pub struct CscCache {
    rows: usize,
    cols: usize,
    i: Vec<usize>,
    j: Vec<usize>,
    colptr: Vec<usize>,
    rowval: Vec<usize>,
    /// Per triplet: its entry in the compressed form, and whether it is that entry's
    /// first term (assigned rather than added, as `to_csc` does).
    pos: Vec<usize>,
    first: Vec<bool>,
}

impl CscCache {
    /// `t` in compressed-column form ([`Triplets::to_csc`]).
    pub fn to_csc(&mut self, t: &Triplets) -> CscMatrix<f64> {
        self.pattern_changed(t);
        let mut val = vec![0.0; self.rowval.len()];
        self.values_into(t, &mut val);
        CscMatrix::new(
            self.rows,
            self.cols,
            self.colptr.clone(),
            self.rowval.clone(),
            val,
        )
    }

    /// Make `t`'s pattern the cached one; true when it differs from the cached one (always
    /// on the first call).
    pub fn pattern_changed(&mut self, t: &Triplets) -> bool {
        let cached = !self.colptr.is_empty();
        if cached && t.rows == self.rows && t.cols == self.cols && t.i == self.i && t.j == self.j {
            return false;
        }
        let nnz = t.v.len();
        let mut start = vec![0usize; t.cols + 1];
        for &j in &t.j {
            start[j + 1] += 1;
        }
        for c in 0..t.cols {
            start[c + 1] += start[c];
        }
        // Triplets by column in input order, then (stably) by row within each column.
        let mut by_col = vec![0usize; nnz];
        let mut next = start.clone();
        for k in 0..nnz {
            by_col[next[t.j[k]]] = k;
            next[t.j[k]] += 1;
        }
        self.colptr = vec![0usize; t.cols + 1];
        self.rowval.clear();
        self.pos = vec![0; nnz];
        self.first = vec![false; nnz];
        for c in 0..t.cols {
            let col = &mut by_col[start[c]..start[c + 1]];
            col.sort_by_key(|&k| t.i[k]);
            let mut last: Option<usize> = None;
            for &k in col.iter() {
                if last != Some(t.i[k]) {
                    self.rowval.push(t.i[k]);
                    self.first[k] = true;
                    last = Some(t.i[k]);
                }
                self.pos[k] = self.rowval.len() - 1;
            }
            self.colptr[c + 1] = self.rowval.len();
        }
        self.rows = t.rows;
        self.cols = t.cols;
        self.i.clone_from(&t.i);
        self.j.clone_from(&t.j);
        true
    }

    /// Column pointers and row indices of the cached pattern.
    pub fn structure(&self) -> (&[usize], &[usize]) {
        (&self.colptr, &self.rowval)
    }

    /// The compressed values of `t`, whose pattern must be the cached one.
    pub fn values_into(&self, t: &Triplets, val: &mut [f64]) {
        debug_assert!(t.i == self.i && t.j == self.j, "pattern not cached");
        for (k, &v) in t.v.iter().enumerate() {
            let p = self.pos[k];
            if self.first[k] {
                val[p] = v;
            } else {
                val[p] += v;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A cache reused across value changes and a pattern change gives a fresh
    /// conversion's answer bit for bit.
    #[test]
    fn csc_cache_equals_to_csc_works() {
        let mut t = Triplets::new(4, 3);
        for (i, j, v) in [
            (2, 0, 1.5),
            (0, 0, 2.0),
            (2, 0, -0.0),
            (3, 2, 0.1),
            (1, 1, 0.0),
        ] {
            t.push(i, j, v);
        }
        let mut cache = CscCache::default();
        for scale in [1.0, -3.0] {
            t.v.iter_mut().for_each(|v| *v *= scale);
            let (a, b) = (cache.to_csc(&t), t.to_csc());
            assert_eq!((a.colptr, a.rowval), (b.colptr, b.rowval));
            let bits = |m: &[f64]| m.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&a.nzval), bits(&b.nzval));
        }
        t.push(0, 2, 4.0);
        let (a, b) = (cache.to_csc(&t), t.to_csc());
        assert_eq!((a.colptr, a.rowval, a.nzval), (b.colptr, b.rowval, b.nzval));
    }

    #[test]
    fn triplets_to_csc_sums_duplicates_works() {
        let mut t = Triplets::new(3, 2);
        t.push(2, 0, 1.0);
        t.push(0, 0, 2.0);
        t.push(2, 0, 3.0);
        t.push(1, 1, 0.0);
        let m = t.to_csc();
        assert_eq!(m.colptr, vec![0, 2, 3]);
        assert_eq!(m.rowval, vec![0, 2, 1]);
        assert_eq!(m.nzval, vec![2.0, 4.0, 0.0]);
    }
}
