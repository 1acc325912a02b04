//! Size settings bounded by the machine's memory: a configuration states what its biggest buffers will take, and
//! one that cannot fit is refused by name before anything is allocated (instead of an abort mid-allocation).

/// Physical memory in bytes (`MemTotal` of /proc/meminfo; None where it cannot be read).
pub fn total_bytes() -> Option<f64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemTotal:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024.0)
}

/// One buffer a configuration allocates: what it is, the keys that size it, and its bytes.
pub struct Need {
    pub what: &'static str,
    pub keys: &'static str,
    pub bytes: f64,
}

/// Refuses `needs` whose sum exceeds `limit` bytes (the machine's memory when None), naming the biggest.
pub fn check_fits(needs: &[Need], limit: Option<f64>) -> Result<(), crate::CoreError> {
    let Some(limit) = limit.or_else(total_bytes) else {
        return Ok(());
    };
    let sum: f64 = needs.iter().map(|n| n.bytes).sum();
    if sum <= limit {
        return Ok(());
    }
    let big = needs
        .iter()
        .max_by(|a, b| a.bytes.total_cmp(&b.bytes))
        .expect("a sum above the limit has terms");
    let gib = |b: f64| b / (1u64 << 30) as f64;
    Err(crate::CoreError::Config(format!(
        "this configuration needs about {:.1} GiB, more than this machine's {:.1} GiB; the largest part is {} \
         ({:.1} GiB, sized by {}): lower those settings",
        gib(sum),
        gib(limit),
        big.what,
        gib(big.bytes),
        big.keys
    )))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_need_past_the_limit_is_refused_naming_its_keys() {
        let needs = [
            Need {
                what: "small",
                keys: "a",
                bytes: 1.0,
            },
            Need {
                what: "attention scores",
                keys: "actor.history",
                bytes: 100.0,
            },
        ];
        check_fits(&needs, Some(200.0)).unwrap();
        let e = check_fits(&needs, Some(50.0)).unwrap_err().to_string();
        assert!(
            e.contains("attention scores") && e.contains("actor.history"),
            "{e}"
        );
    }
}
