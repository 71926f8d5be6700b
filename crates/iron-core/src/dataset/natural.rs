//! Natural ordering of view names: digit runs compare as numbers, so "2.png" < "10.png".

use std::cmp::Ordering;

/// Compares two names "naturally": the strings are split into runs of ASCII digits and runs of
/// other characters; digit runs compare by numeric value (any length, leading zeros ignored),
/// other runs byte-wise. Ties (e.g. "01" vs "1") fall back to plain string order, so the order
/// is total and deterministic.
pub fn natural_cmp(a: &str, b: &str) -> Ordering {
    let (mut x, mut y) = (a.as_bytes(), b.as_bytes());
    loop {
        match (x.first(), y.first()) {
            (None, None) => return a.cmp(b),
            (None, Some(_)) => return Ordering::Less,
            (Some(_), None) => return Ordering::Greater,
            (Some(cx), Some(cy)) => {
                let (dx, dy) = (cx.is_ascii_digit(), cy.is_ascii_digit());
                let (rx, tx) = split_run(x, dx);
                let (ry, ty) = split_run(y, dy);
                let ord = match (dx, dy) {
                    (true, true) => cmp_digits(rx, ry),
                    _ => rx.cmp(ry),
                };
                if ord != Ordering::Equal {
                    return ord;
                }
                x = tx;
                y = ty;
            }
        }
    }
}

fn split_run(s: &[u8], digits: bool) -> (&[u8], &[u8]) {
    let n = s
        .iter()
        .position(|c| c.is_ascii_digit() != digits)
        .unwrap_or(s.len());
    s.split_at(n)
}

fn cmp_digits(a: &[u8], b: &[u8]) -> Ordering {
    let strip = |s: &[u8]| -> usize { s.iter().position(|&c| c != b'0').unwrap_or(s.len()) };
    let (a, b) = (&a[strip(a)..], &b[strip(b)..]);
    a.len().cmp(&b.len()).then_with(|| a.cmp(b))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn orders_numbers_by_value() {
        let mut v = vec![
            "10.png", "2.png", "1.png", "b1.png", "a10.png", "a9.png", "01.png",
        ];
        v.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(
            v,
            [
                "01.png", "1.png", "2.png", "10.png", "a9.png", "a10.png", "b1.png"
            ]
        );
        assert_eq!(natural_cmp("x", "x"), Ordering::Equal);
        assert_eq!(
            natural_cmp("99999999999999999999999", "100000000000000000000000"),
            Ordering::Less
        );
    }
}
