//! Learning-rate schedules: closed-form values and serde.

use iron_neural::schedule::LrSchedule;

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-15 * b.abs().max(1.0)
}

#[test]
fn neus_warmup_cosine_closed_form() {
    let s = LrSchedule::neus(100_000);
    s.validate().unwrap();
    let base = 5e-4;
    // Warm-up: linear from 0.
    assert_eq!(s.lr(base, 0), 0.0);
    assert!(close(s.lr(base, 2500), 2.5e-4));
    assert!(close(s.factor(4999), 4999.0 / 5000.0));
    // Start of the decay: factor 1.
    assert!(close(s.factor(5000), 1.0));
    // Half-way through the decay: cos(π/2) = 0 -> (1 + alpha) / 2.
    assert!(close(s.factor(52_500), 0.525));
    // A quarter: (cos(π/4) + 1)/2 * 0.95 + 0.05.
    let q = ((std::f64::consts::FRAC_PI_4).cos() + 1.0) * 0.5 * 0.95 + 0.05;
    assert!(close(s.factor(28_750), q));
    // End: alpha, and it stays there.
    assert!(close(s.factor(100_000), 0.05));
    assert!(close(s.factor(250_000), 0.05));
    assert!(close(s.lr(base, 100_000), 2.5e-5));
    // Monotone decay after the warm-up.
    let mut last = f64::INFINITY;
    for it in (5000..=100_000).step_by(500) {
        let f = s.factor(it);
        assert!(f <= last && (0.05..=1.0).contains(&f));
        last = f;
    }
}

#[test]
fn no_warm_up_and_constant() {
    let s = LrSchedule::WarmupCosine {
        warm_up: 0,
        hold: 0,
        end: 10,
        alpha: 0.0,
    };
    assert!(close(s.factor(0), 1.0));
    assert!(close(s.factor(5), 0.5));
    assert!(close(s.factor(10), 0.0));
    assert_eq!(LrSchedule::Constant.factor(0), 1.0);
    assert_eq!(LrSchedule::Constant.lr(1e-2, 49_999), 1e-2);
}

/// `hold` iterations at 1 between the warm-up and the cosine, which then runs over what is
/// left up to `end`.
#[test]
fn hold_then_cosine() {
    let s = LrSchedule::WarmupCosine {
        warm_up: 10,
        hold: 20,
        end: 50,
        alpha: 0.2,
    };
    assert!(close(s.factor(5), 0.5));
    assert!((10..30).all(|it| s.factor(it) == 1.0));
    assert!(close(s.factor(40), 0.6));
    assert!(close(s.factor(50), 0.2) && close(s.factor(70), 0.2));
    let bad = LrSchedule::WarmupCosine {
        warm_up: 10,
        hold: 40,
        end: 50,
        alpha: 0.2,
    };
    assert!(format!("{}", bad.validate().unwrap_err()).contains("warm_up + hold"));
    let overflow = LrSchedule::WarmupCosine {
        warm_up: u64::MAX,
        hold: 1,
        end: 50,
        alpha: 0.2,
    };
    assert!(overflow.validate().is_err());
}

#[test]
fn validation() {
    let bad = LrSchedule::WarmupCosine {
        warm_up: 10,
        hold: 0,
        end: 10,
        alpha: 0.05,
    };
    assert!(format!("{}", bad.validate().unwrap_err()).contains("end (10)"));
    let bad = LrSchedule::WarmupCosine {
        warm_up: 1,
        hold: 0,
        end: 10,
        alpha: 1.5,
    };
    assert!(bad.validate().is_err());
    LrSchedule::Constant.validate().unwrap();
}

#[derive(serde::Serialize, serde::Deserialize, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
struct Train {
    schedule: LrSchedule,
}

#[test]
fn serde_round_trip_and_typos() {
    let t: Train = toml::from_str(
        "[schedule]\nkind = \"warmup_cosine\"\nwarm_up = 5000\nend = 100000\nalpha = 0.05\n",
    )
    .unwrap();
    assert_eq!(t.schedule, LrSchedule::neus(100_000));
    let text = toml::to_string(&t).unwrap();
    assert_eq!(toml::from_str::<Train>(&text).unwrap(), t);
    let c: Train = toml::from_str("schedule = { kind = \"constant\" }").unwrap();
    assert_eq!(c.schedule, LrSchedule::Constant);
    let typo = toml::from_str::<Train>(
        "[schedule]\nkind = \"warmup_cosine\"\nwarmup = 5000\nend = 100000\nalpha = 0.05\n",
    );
    assert!(typo.is_err());
    assert!(toml::from_str::<Train>("schedule = { kind = \"step\" }").is_err());
}
