//! metrics.jsonl: one object per line, flushed, truncated consistently on resume.

use std::fs;

use iron_neural::logging::{MetricsLog, MetricsRecord, read_metrics};

fn rec(stage: u32, it: u64) -> MetricsRecord {
    MetricsRecord::new(stage, it, 5e-4 * it as f64, it as f64 * 0.5)
        .with_loss("total", 1.0 / (1 + it) as f64)
        .with_loss("eikonal", 0.01)
        .with_psnr(20.0 + it as f64 / 100.0)
}

#[test]
fn lines_are_json_objects_written_immediately() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run/metrics.jsonl");
    let mut log = MetricsLog::create(&path).unwrap();
    let mut r = rec(1, 100);
    r.extra.insert("inv_s".into(), serde_json::json!(64.5));
    log.log(&r).unwrap();
    // Visible before the logger is dropped.
    let text = fs::read_to_string(&path).unwrap();
    assert_eq!(text.lines().count(), 1);
    let v: serde_json::Value = serde_json::from_str(text.lines().next().unwrap()).unwrap();
    assert_eq!(v["iteration"], 100);
    assert_eq!(v["stage"], 1);
    assert_eq!(v["loss"]["eikonal"], 0.01);
    assert_eq!(v["inv_s"], 64.5);
    assert_eq!(v["lr"], 5e-4 * 100.0);
    assert_eq!(v["seconds"], 50.0);
    log.log(&MetricsRecord::new(1, 200, 1e-4, 60.0)).unwrap();
    let back = read_metrics(&path).unwrap();
    assert_eq!(back[0], r);
    assert_eq!(back[1].psnr, None);
    // Non-finite values are written as null and read back as NaN.
    log.log(&MetricsRecord::new(1, 300, 1e-4, 61.0).with_loss("total", f64::NAN))
        .unwrap();
    let back = read_metrics(&path).unwrap();
    assert!(back[2].loss["total"].is_nan());
    // create() starts over.
    drop(log);
    MetricsLog::create(&path).unwrap();
    assert_eq!(fs::read_to_string(&path).unwrap(), "");
}

#[test]
fn resume_truncates_after_the_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("metrics.jsonl");
    let mut log = MetricsLog::create(&path).unwrap();
    for it in (100..=1000).step_by(100) {
        log.log(&rec(1, it)).unwrap();
    }
    for it in (50..=300).step_by(50) {
        log.log(&rec(2, it)).unwrap();
    }
    drop(log);

    // Resume stage 2 from iteration 150: stage 1 intact, stage 2 up to 150.
    let mut log = MetricsLog::resume(&path, 2, 150).unwrap();
    let its: Vec<(u32, u64)> = read_metrics(&path)
        .unwrap()
        .iter()
        .map(|r| (r.stage, r.iteration))
        .collect();
    assert_eq!(its.len(), 13);
    assert_eq!(its[9..], [(1, 1000), (2, 50), (2, 100), (2, 150)]);
    log.log(&rec(2, 200)).unwrap();
    drop(log);

    // Resume stage 1 from 400: later stage-1 lines and all of stage 2 go.
    MetricsLog::resume(&path, 1, 400)
        .unwrap()
        .log(&rec(1, 500))
        .unwrap();
    let its: Vec<u64> = read_metrics(&path)
        .unwrap()
        .iter()
        .map(|r| r.iteration)
        .collect();
    assert_eq!(its, [100, 200, 300, 400, 500]);

    // A torn last line (crash while writing) is dropped.
    let mut text = fs::read_to_string(&path).unwrap();
    text.push_str("{\"stage\":1,\"iteration\":6");
    fs::write(&path, &text).unwrap();
    MetricsLog::resume(&path, 1, 10_000)
        .unwrap()
        .log(&rec(1, 600))
        .unwrap();
    let its: Vec<u64> = read_metrics(&path)
        .unwrap()
        .iter()
        .map(|r| r.iteration)
        .collect();
    assert_eq!(its, [100, 200, 300, 400, 500, 600]);

    // Resuming from 0 keeps nothing of that stage; a missing file is created.
    MetricsLog::resume(&path, 1, 0).unwrap();
    assert_eq!(fs::read_to_string(&path).unwrap(), "");
    let fresh = dir.path().join("new.jsonl");
    MetricsLog::resume(&fresh, 1, 10).unwrap();
    assert!(fresh.exists());

    // A corrupt complete line is an error naming the file and line, and changes nothing.
    fs::write(
        &path,
        "{\"stage\":1,\"iteration\":1,\"loss\":{},\"lr\":0,\"seconds\":0}\nnot json\n",
    )
    .unwrap();
    let e = format!("{:#}", MetricsLog::resume(&path, 1, 5).unwrap_err());
    assert!(e.contains("metrics.jsonl line 2"), "{e}");
    assert!(fs::read_to_string(&path).unwrap().contains("not json"));
}
