//! Buffers whose size comes from a caller: allocation failure is an error, not an abort.

use crate::error::{CoreError, Result};

/// A vector of `len` copies of `value`; `name` is the argument that set the size.
pub fn try_filled<T: Clone>(name: &'static str, value: T, len: usize) -> Result<Vec<T>> {
    let mut out = Vec::new();
    out.try_reserve_exact(len).map_err(|_| {
        CoreError::invalid(
            name,
            format!(
                "cannot allocate {len} values of {} bytes",
                std::mem::size_of::<T>()
            ),
        )
    })?;
    out.resize(len, value);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn filled_and_refused() {
        assert_eq!(try_filled("n", 7_u8, 3).unwrap(), vec![7, 7, 7]);
        assert!(try_filled("n", 0_u64, usize::MAX / 4).is_err());
    }
}
