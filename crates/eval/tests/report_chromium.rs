//! The report opened in headless Chromium: it loads and renders to a screenshot. Skips (with a
//! message) where `chromium` is not on PATH, as on CI machines without it
//! (`apt-get install -y chromium` brings it on Debian).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use llmctrl_control::systems::by_name;
use llmctrl_eval::smoke::PNG_SIGNATURE;
use llmctrl_eval::{evaluate, write, write_report, Controller, EvalOptions};
use llmctrl_tasks::dataset::generate_record;
use llmctrl_tasks::{Strategy, Task};

fn find_on_path(name: &str) -> Option<PathBuf> {
    std::env::var_os("PATH").and_then(|paths| {
        std::env::split_paths(&paths)
            .map(|d| d.join(name))
            .find(|p| p.is_file())
    })
}

/// Width and height from a PNG's IHDR chunk.
fn png_size(bytes: &[u8]) -> (u32, u32) {
    let be = |i: usize| u32::from_be_bytes([bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]]);
    (be(16), be(20))
}

fn screenshot(chromium: &Path, page: &Path, out: &Path, profile: &Path) -> bool {
    let mut child = Command::new(chromium)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            "--hide-scrollbars",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .arg(format!("--screenshot={}", out.display()))
        .arg("--window-size=1280,2000")
        .arg(format!("file://{}", page.display()))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("chromium starts");
    let t0 = Instant::now();
    loop {
        if let Ok(Some(status)) = child.try_wait() {
            return status.success();
        }
        if t0.elapsed() > Duration::from_secs(90) {
            let _ = child.kill();
            let _ = child.wait();
            return false;
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

#[test]
fn the_report_renders_in_headless_chromium() {
    let Some(chromium) = find_on_path("chromium").or_else(|| find_on_path("chromium-browser"))
    else {
        eprintln!(
            "skipped: chromium is not on PATH (apt-get install -y chromium to run this check)"
        );
        return;
    };
    let run = std::env::temp_dir().join(format!("llmctrl-eval-chromium-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&run);
    let task = Task::new("van_der_pol").unwrap();
    let recs: Vec<_> = (0..3)
        .map(|i| generate_record(&task, 3, i, Strategy::Optimal).unwrap())
        .collect();
    let sys = by_name("van_der_pol").unwrap();
    let eval = evaluate(
        sys.as_ref(),
        &recs,
        &[Controller::Expert, Controller::Zero],
        &EvalOptions::default(),
    )
    .unwrap();
    write(&eval, &run.join("eval")).unwrap();
    let rep = write_report(&run).unwrap();
    let shot = run.join("screenshot.png");
    let profile = run.join("chromium-profile");
    assert!(
        screenshot(&chromium, &rep.html, &shot, &profile),
        "chromium failed to render {}",
        rep.html.display()
    );
    let bytes = std::fs::read(&shot).unwrap();
    assert_eq!(&bytes[..8], &PNG_SIGNATURE);
    assert_eq!(png_size(&bytes), (1280, 2000));
    // A page of text alone compresses to a few kB; the plots make it far larger.
    assert!(
        bytes.len() > 40_000,
        "screenshot is only {} bytes",
        bytes.len()
    );
    std::fs::remove_dir_all(&run).unwrap();
}
