//! The report's tests.
#[test]
fn plots_come_in_stand_walk_run_order_and_captions_have_no_raw_backticks() {
    use std::path::PathBuf;
    let mut p: Vec<PathBuf> = [
        "report_walker-run.png",
        "learning_curve_walker-walk.png",
        "report_walker-stand.png",
        "learning_curve_walker-run.png",
        "learning_curve_walker-stand.png",
        "normaliser_walker-stand.png",
        "learning_curve_cheetah-run.png",
    ]
    .iter()
    .map(PathBuf::from)
    .collect();
    p.sort_by_key(|x| super::png_order(x));
    let names: Vec<String> = p.iter().map(|x| x.display().to_string()).collect();
    assert_eq!(
        names,
        [
            "learning_curve_walker-stand.png",
            "learning_curve_walker-walk.png",
            "learning_curve_walker-run.png",
            "learning_curve_cheetah-run.png",
            "normaliser_walker-stand.png",
            "report_walker-stand.png",
            "report_walker-run.png",
        ]
    );
    assert_eq!(
        super::inline_code("from `anchors/`, a < b"),
        "from <code>anchors/</code>, a &lt; b"
    );
}

#[test]
fn every_variant_has_one_colour_of_its_own() {
    // The finetune-walker arms, TD-MPC2 and the published curves: each its own colour, the same in every plot.
    let labels = [
        "ppo-pretrained",
        "ppo-pretrained-fresh-norm",
        "ppo-random",
        "ppo-random-pretrained-norm",
        "ppo-mlp",
        "sac-pretrained",
        "sac-pretrained-fresh-norm",
        "sac-random",
        "sac-mlp",
        "sac-mlp-norm",
        "sb3-sac",
        "tdmpc2",
        "TD-MPC2 (published)",
        "SAC (published)",
        "URLB ICM, 100k fine-tuning",
        "URLB CIC, 100k fine-tuning",
    ];
    let colours: Vec<(u8, u8, u8)> = labels
        .iter()
        .map(|l| {
            let c = crate::color_of(l).unwrap_or_else(|| panic!("{l} has no colour"));
            (c.0, c.1, c.2)
        })
        .collect();
    let mut distinct = colours.clone();
    distinct.sort();
    distinct.dedup();
    assert_eq!(distinct.len(), labels.len(), "{colours:?}");
    assert!(crate::color_of("seed 3").is_none());
}

/// The TD-MPC2 authors' SAC on walker-stand: rows `100000,209.7,3`, `100000,424.5,2`, `100000,390.1,1` (341.4
/// on average, the "341 at 100k"). Their steps are environment steps: the mean lands at 100k, not 200k.
#[test]
fn anchor_steps_are_environment_steps_as_written() {
    let path = super::anchors_dir().join("tdmpc2-results/sac/walker-stand.csv");
    let curve = super::anchor_curve(&path).unwrap();
    let at = |s: f64| curve.iter().find(|p| p.0 == s).map(|p| p.1);
    let y = at(100_000.0).expect("a point at step 100000");
    assert!((y - (209.7 + 424.5 + 390.1) / 3.0).abs() < 1e-9, "{y}");
    assert_eq!(
        curve.last().map(|p| p.0),
        Some(4_000_000.0),
        "the CSV's last row is at 4M"
    );
    let tdmpc2 =
        super::anchor_curve(&super::anchors_dir().join("tdmpc2-results/tdmpc2/walker-stand.csv"))
            .unwrap();
    let y = tdmpc2.iter().find(|p| p.0 == 100_000.0).unwrap().1;
    assert!((y - 981.2).abs() < 0.1, "TD-MPC2 walker-stand at 100k: {y}");
}

/// Issue 41 item 6: published anchors are markers at the steps they were measured, none past the experiment's
/// last step; URLB's 100k numbers only where the experiment reaches 100k.
#[test]
fn published_anchors_are_markers_at_their_measured_steps() {
    let published = super::published().unwrap();
    let at = |xmax: f64| super::published_markers("walker-stand", xmax, &published).unwrap();
    let c = at(100_352.0);
    assert!(c.iter().all(|c| c.markers));
    let steps = |c: &crate::Curve| c.points.iter().map(|p| p.0).collect::<Vec<_>>();
    assert_eq!(
        steps(&c[0]),
        vec![0.0, 100_000.0],
        "TD-MPC2: {}",
        c[0].label
    );
    assert_eq!(steps(&c[1]), vec![0.0, 100_000.0], "SAC: {}", c[1].label);
    assert_eq!(c.len(), 4, "URLB's two numbers at 100k");
    assert_eq!(steps(&c[2]), vec![100_000.0]);
    // A 50k experiment: only the step-0 points were measured inside it; nothing is drawn at 50k.
    let c = at(50_000.0);
    assert_eq!(c.len(), 2);
    assert_eq!(steps(&c[0]), vec![0.0]);
    // The legend goes to the corner with the fewest points: here the empty lower right.
    let pts = |v: Vec<(f64, f64)>| crate::Curve {
        label: "x".into(),
        points: v.into_iter().map(|(x, y)| (x, y, y, y)).collect(),
        seeds: Vec::new(),
        markers: true,
    };
    let corner =
        |c: &[crate::Curve]| format!("{:?}", crate::legend_corner(c, (0.0, 100.0), (0.0, 100.0)));
    assert_eq!(
        corner(&[pts(vec![(1.0, 99.0), (99.0, 99.0)])]),
        "LowerRight"
    );
    assert_eq!(
        corner(&[pts(vec![(99.0, 1.0), (1.0, 99.0), (99.0, 99.0)])]),
        "LowerLeft"
    );
}

/// `--with` adds another experiment's entries to the table and to the anchor plots of their task.
#[test]
fn joined_experiments_appear_in_the_table_and_plots() {
    use crate::{Entry, write_summary};
    let root = std::env::temp_dir().join(format!("bsp-report-with-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let (a, b) = (root.join("finetune"), root.join("tdmpc2"));
    for d in [&a, &b] {
        std::fs::create_dir_all(d).unwrap();
    }
    let e = |v: &str, s: usize, x: f64| Entry::new("walker-stand", v, s, vec![x, x + 1.0, x + 2.0]);
    write_summary(
        &a,
        "finetune-walker",
        "bsp experiment finetune-walker",
        &[
            e("sac-mlp", 0, 10.0),
            e("sac-mlp", 50_000, 500.0),
            e("sac-mlp", 100_000, 900.0),
        ],
    )
    .unwrap();
    write_summary(
        &b,
        "tdmpc2-walker",
        "bsp experiment tdmpc2-walker",
        &[e("tdmpc2", 0, 20.0), e("tdmpc2", 50_000, 800.0)],
    )
    .unwrap();
    super::run(super::ReportArgs {
        dir: a.clone(),
        out: None,
        with: vec![b.clone()],
    })
    .unwrap();
    let md = std::fs::read_to_string(a.join("report.md")).unwrap();
    assert!(
        md.contains("| walker-stand | sac-mlp |") && md.contains("| walker-stand | tdmpc2 |"),
        "{md}"
    );
    assert!(md.contains("Joined from other experiments: `tdmpc2-walker`"));
    assert!(a.join("report_walker-stand.png").exists());
    // Beside the published numbers at 100k: the best variant there (sac-mlp: IQM of 900, 901, 902) and the
    // TD-MPC2 authors' means at step 100,000 (TD-MPC2 981.2, their SAC 341.4 on walker-stand).
    assert!(
        md.contains(
            "| walker-stand | sac-mlp 901.0 [900.0, 902.0] (3 seeds) | 981.2 | 341.4 | 868 | 968 |"
        ),
        "{md}"
    );
    let html = std::fs::read_to_string(a.join("report.html")).unwrap();
    assert!(html.contains("<h2>Beside the published results at 100k environment steps</h2>"));
    let _ = std::fs::remove_dir_all(&root);
}

/// The HTML page as a person opens it: Debian's `chromium`, headless, loads report.html (a copy with a script
/// that counts the images that decoded into the title); every plot of the directory is on the page and
/// decoded, and the text it shows, the configurations' TOML aside, holds no raw Markdown (the README is rendered,
/// captions have no backticks). The across-task aggregates and their performance profile are there.
#[test]
fn the_html_report_renders_in_headless_chromium_with_every_plot_and_no_raw_markdown() {
    use crate::{Curve, Entry, plot, write_summary};
    let ok = std::process::Command::new("chromium")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    assert!(
        ok,
        "Debian's chromium is needed for this test: `apt-get install chromium` (bash scripts/test.sh installs it)"
    );
    let dir = std::env::temp_dir().join(format!("bsp-report-chromium-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let mut entries = Vec::new();
    for (k, task) in ["walker-stand", "walker-walk"].iter().enumerate() {
        for (j, v) in ["ppo-pretrained", "ppo-random"].iter().enumerate() {
            for s in [0, 50_000, 100_000] {
                let x = 100.0 + s as f64 / 200.0 + 30.0 * j as f64 + 10.0 * k as f64;
                entries.push(Entry::new(task, v, s, vec![x, x + 20.0, x + 40.0]));
            }
        }
        let refs: Vec<&Entry> = entries.iter().filter(|e| e.task == *task).collect();
        plot(
            &dir.join(format!("learning_curve_{task}")),
            task,
            "eval return",
            &[Curve::from_entries("ppo-pretrained", &refs, false)],
        )
        .unwrap();
    }
    write_summary(
        &dir,
        "finetune-walker",
        "bsp experiment finetune-walker",
        &entries,
    )
    .unwrap();
    std::fs::write(
        dir.join("README.md"),
        "# finetune-walker\n\nCommand: `bsp experiment finetune-walker`\n\n## Reading\n\n- **bold** and \
         `code` and [a link](https://example.org)\n\n| a | b |\n|---|---|\n| 1 | 2 |\n",
    )
    .unwrap();
    std::fs::write(
        dir.join("config-walker-stand.toml"),
        "[sac]\nbatch_size = 256\n",
    )
    .unwrap();
    super::run(super::ReportArgs {
        dir: dir.clone(),
        out: None,
        with: vec![],
    })
    .unwrap();
    let pngs = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .filter(|e| e.path().extension().is_some_and(|x| x == "png"))
        .count();
    assert!(dir.join("profile_100k.png").exists());
    let html = std::fs::read_to_string(dir.join("report.html")).unwrap();
    let probe = html.replace(
        "</body>",
        "<script>window.addEventListener('load',()=>{const im=[...document.images];document.title=\
         im.filter(i=>i.complete&&i.naturalWidth>0).length+'/'+im.length;});</script></body>",
    );
    let page = dir.join("check.html");
    std::fs::write(&page, probe).unwrap();
    let out = std::process::Command::new("chromium")
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--virtual-time-budget=10000",
            "--dump-dom",
        ])
        .arg(format!("file://{}", page.display()))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let dom = String::from_utf8_lossy(&out.stdout).to_string();
    let title = dom
        .split_once("<title>")
        .and_then(|(_, t)| t.split_once("</title>"))
        .map(|(t, _)| t.to_string())
        .unwrap();
    assert_eq!(
        title,
        format!("{pngs}/{pngs}"),
        "images decoded / on the page"
    );
    // The visible text: scripts and the TOML blocks out, then the tags, entities decoded.
    let cut = |s: &str, open: &str, close: &str| {
        let (mut kept, mut rest) = (String::new(), s);
        while let Some(i) = rest.find(open) {
            kept.push_str(&rest[..i]);
            rest = rest[i..].split_once(close).map_or("", |x| x.1);
        }
        kept + rest
    };
    let text = cut(
        &cut(&dom, "<script", "</script>"),
        "<pre class=\"toml\"",
        "</pre>",
    );
    let mut visible = String::new();
    let mut in_tag = false;
    for c in text.chars() {
        match c {
            '<' => in_tag = true,
            '>' => in_tag = false,
            c if !in_tag => visible.push(c),
            _ => {}
        }
    }
    let visible = visible
        .replace("&gt;", ">")
        .replace("&lt;", "<")
        .replace("&amp;", "&");
    for raw in ["**", "`", "](", "|---", "\n#"] {
        assert!(
            !visible.contains(raw),
            "raw Markdown {raw:?} on the page: {visible}"
        );
    }
    assert!(visible.contains("Across tasks (rliable-style aggregates)"));
    assert!(visible.contains("P(ppo-pretrained > ppo-random)"));
    assert!(dom.contains("<strong>bold</strong>") && dom.contains("<code>code</code>"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// The aggregates read episode returns of suite tasks: a summary per body (pretrain-explorers') gets none.
#[test]
fn across_task_aggregates_skip_summaries_that_are_not_task_returns() {
    use crate::Entry;
    let e = |t: &str, v: &str| Entry::new(t, v, 100_000, vec![0.3, 0.4]);
    let dir = std::env::temp_dir();
    let bodies = [
        e("walker", "ppo"),
        e("humanoid", "ppo"),
        e("walker", "ddpg"),
        e("humanoid", "ddpg"),
    ];
    assert!(super::across_tasks(&bodies, &dir).unwrap().is_none());
    let tasks = [
        e("walker-stand", "sac-pretrained"),
        e("walker-walk", "sac-pretrained"),
    ];
    let a = super::across_tasks(&tasks, &dir).unwrap().unwrap();
    assert_eq!(a.iqm.len(), 1);
    assert!(
        a.iqm[0][4].starts_with("0.000 ["),
        "returns are divided by 1000: {}",
        a.iqm[0][4]
    );
}

#[test]
fn base64_matches_the_rfc_examples() {
    for (i, o) in [
        ("", ""),
        ("f", "Zg=="),
        ("fo", "Zm8="),
        ("foo", "Zm9v"),
        ("foobar", "Zm9vYmFy"),
    ] {
        assert_eq!(super::base64(i.as_bytes()), o);
    }
}
