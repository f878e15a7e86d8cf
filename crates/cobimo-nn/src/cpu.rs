//! The raw-pointer primitives of the CPU passes: a pointer rayon tasks share ([`Ptr`], each
//! task writing its own range), strided read-only matrix views ([`Mat`]), buffers gemm
//! overwrites ([`uninit`]) and gemm into raw memory ([`gemm_into`]). Each `unsafe` says why
//! it holds; callers keep the contracts written on the unsafe functions.

/// A raw pointer that may cross into rayon tasks: every task writes a disjoint range.
#[derive(Clone, Copy)]
pub(crate) struct Ptr(pub(crate) *mut f32);
unsafe impl Send for Ptr {}
unsafe impl Sync for Ptr {}

impl Ptr {
    /// Through a method, so closures capture the whole `Ptr` (Sync), not its field.
    pub(crate) fn at(self, offset: usize) -> *mut f32 {
        self.0.wrapping_add(offset)
    }

    /// The `len` values from `offset` on.
    ///
    /// # Safety
    /// They lie within the buffer, which outlives `'x`, and nothing else reads or writes
    /// them meanwhile.
    pub(crate) unsafe fn slice<'x>(self, offset: usize, len: usize) -> &'x mut [f32] {
        // SAFETY: the caller's contract.
        unsafe { std::slice::from_raw_parts_mut(self.at(offset), len) }
    }
}

/// A buffer for gemm to overwrite (`accumulate = false` writes every value), without the
/// zero-fill pass.
pub(crate) fn uninit(len: usize) -> Vec<f32> {
    let mut v = Vec::with_capacity(len);
    // SAFETY: f32 has no invalid bit patterns, and every caller overwrites all `len`
    // values before reading any.
    #[allow(clippy::uninit_vec)]
    unsafe {
        v.set_len(len)
    };
    v
}

/// Row-major matrices as (pointer, column stride, row stride).
#[derive(Clone, Copy)]
pub(crate) struct Mat {
    pub(crate) ptr: *const f32,
    pub(crate) cs: isize,
    pub(crate) rs: isize,
}
// Read-only views of buffers that outlive the parallel section.
unsafe impl Send for Mat {}
unsafe impl Sync for Mat {}

impl Mat {
    /// A row-major `[rows, cols]` block at `ptr`; `transposed` reads it as `[cols, rows]`.
    pub(crate) fn new(ptr: *const f32, cols: usize, transposed: bool) -> Mat {
        if transposed {
            Mat {
                ptr,
                cs: cols as isize,
                rs: 1,
            }
        } else {
            Mat {
                ptr,
                cs: 1,
                rs: cols as isize,
            }
        }
    }

    /// The row-major `[_, cols]` matrix at `ptr`.
    pub(crate) fn rows(ptr: *const f32, cols: usize) -> Mat {
        Mat::new(ptr, cols, false)
    }

    /// The transpose of the row-major `[_, cols]` matrix at `ptr`.
    pub(crate) fn cols(ptr: *const f32, cols: usize) -> Mat {
        Mat::new(ptr, cols, true)
    }

    /// Member `e` of a stack whose members lie `stride` values apart.
    pub(crate) fn member(self, e: usize, stride: usize) -> Mat {
        Mat {
            ptr: self.ptr.wrapping_add(e * stride),
            ..self
        }
    }

    /// The same matrix from row `r` on.
    pub(crate) fn skip_rows(self, r: usize) -> Mat {
        Mat {
            ptr: self.ptr.wrapping_offset(r as isize * self.rs),
            ..self
        }
    }
}

/// dst `[m, n]` (row stride n) = (accumulate ? dst : 0) + a `[m, k]` · b `[k, n]`.
///
/// # Safety
/// `dst` must be valid for `m·n` writes and `a`, `b` for the reads their strides imply.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn gemm_into(
    dst: *mut f32,
    m: usize,
    n: usize,
    k: usize,
    a: Mat,
    b: Mat,
    accumulate: bool,
    par: gemm::Parallelism,
) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        // An empty product: nothing for gemm to write.
        if !accumulate {
            // SAFETY: the caller's contract.
            unsafe { std::slice::from_raw_parts_mut(dst, m * n).fill(0.0) };
        }
        return;
    }
    // SAFETY: the caller's contract.
    unsafe {
        gemm::gemm(
            m, n, k, dst, 1, n as isize, accumulate, a.ptr, a.cs, a.rs, b.ptr, b.cs, b.rs, 1.0,
            1.0, false, false, false, par,
        )
    }
}
