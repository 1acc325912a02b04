//! The spec format's tests: parsing, bad specs named, the built-in specs, the README template.
use super::*;

const MINIMAL: &str = r#"
name = "x"
tasks = ["walker-run"]
steps = 1000
seeds = 2
pretrain_steps = 8000
eval_at = [1000]
[pretrain.c]
algo = "ppo"
variant = "ppo"
[[variants]]
name = "a"
command = "train"
algo = "sac"
set = { sac = { obs_norm = true }, "finetune.replay_init" = "{pretrain}" }
pretrain = "c"
[report]
plot_title = "t"
intro = "i"
plan = "p"
"#;

/// `bsp experiment` arguments as the command line gives them.
fn args(line: &[&str]) -> ExperimentArgs {
    use clap::Parser;
    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        a: ExperimentArgs,
    }
    let mut all = vec!["bsp"];
    all.extend(line);
    Cli::parse_from(all).a
}

/// ablations-walker's BSP arm is finetune-walker's `sac-pretrained` run on pretrain-explorers' `walker-ppo`
/// backbone (shared runs); every other arm pretrains with a configuration of its own; every arm resolves.
#[test]
fn ablations_bsp_arm_shares_finetune_walkers_runs_and_each_ablation_changes_pretraining() {
    let spec = ExperimentSpec::builtin("ablations-walker").unwrap();
    let a = args(&["ablations-walker", "--runs", "/tmp/bsp-abl-test"]);
    let runs = Path::new("/tmp/bsp-abl-test");
    let p = |task: &str, v: &str, seed| plan(&spec, &a, runs, task, v, seed, 1000).unwrap();
    let bsp = p("walker-stand", "bsp", 3);
    assert!(
        bsp.dir
            .ends_with("finetune-walker/walker-stand-sac-pretrained-seed3")
    );
    let bsp_pre = bsp.pre.unwrap();
    assert!(bsp_pre.dir.ends_with("pretrain-explorers/walker-ppo-seed3"));
    for v in spec.variant_names().into_iter().skip(1) {
        for task in ["walker-stand", "walker-walk"] {
            let got = p(task, v, 3);
            assert!(
                got.dir
                    .ends_with(format!("ablations-walker/{task}-{v}-seed3"))
            );
            let pre = got.pre.unwrap();
            assert_ne!(pre.want, bsp_pre.want, "{v}");
            assert_ne!(pre.dir, bsp_pre.dir, "{v}");
        }
    }
    // The hard clip's bounds, written as a TOML table, reach the explorer whole.
    let hard = p("walker-stand", "hard-clip", 0).pre.unwrap().want;
    let text = hard.to_toml();
    assert!(text.contains("clip = \"hard\""), "{text}");
}

#[test]
fn a_readme_template_fills_its_blocks_once_and_names_an_unknown_one() {
    let blocks: BTreeMap<&str, String> =
        [("name", "{steps}".to_string()), ("steps", "9".to_string())]
            .into_iter()
            .collect();
    assert_eq!(
        fill("# {name} {steps} {x} { a }", &blocks),
        "# {steps} 9 {x} { a }"
    );
    let text = MINIMAL.replacen(
        "plan = \"p\"",
        "plan = \"p\"\nreadme = \"{name} {stpes}\"",
        1,
    );
    let e = format!("{:#}", ExperimentSpec::parse(&text, "t").unwrap_err());
    assert!(e.contains("no block {stpes}"), "{e}");
}

#[test]
fn every_builtin_spec_parses() {
    for (name, _) in BUILTIN {
        let s = ExperimentSpec::builtin(name).unwrap();
        assert_eq!(s.name, name);
        assert!(
            s.help.is_some_and(|h| !h.is_empty()),
            "{name}: no help line"
        );
    }
}

#[test]
fn every_committed_spec_file_is_built_in() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/experiments");
    let mut files: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .map(|p| p.file_stem().unwrap().to_string_lossy().to_string())
        .collect();
    files.sort();
    let mut built: Vec<&str> = BUILTIN.iter().map(|b| b.0).collect();
    built.sort();
    assert_eq!(files, built);
}

/// A committed spec read from its file is the built-in experiment (its results' command `bsp experiment NAME`);
/// any other text of the same name, such as the main job's configs/main.toml, is its file
/// (`bsp experiment --spec FILE`).
#[test]
fn a_spec_file_is_named_by_its_file_unless_it_is_the_built_in_text() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let committed =
        ExperimentSpec::read(&root.join("configs/experiments/body-reuse.toml")).unwrap();
    assert_eq!(committed.file, None);
    let main = root.join("configs/main.toml");
    let m = ExperimentSpec::read(&main).unwrap();
    assert_eq!(m.name, "body-reuse");
    assert_eq!(m.file, Some(main.display().to_string()));
    assert_eq!(ExperimentSpec::builtin("body-reuse").unwrap().file, None);
}

#[test]
fn typed_overrides_flatten_to_dotted_keys_with_the_pretraining_run_filled_in() {
    let s = ExperimentSpec::parse(MINIMAL, "test").unwrap();
    let got = overrides(&s.variants[0].set, Some("/r/p \"q\""));
    assert_eq!(got.len(), 2);
    assert_eq!(got[1], "sac.obs_norm=true");
    // A path with quotes stays one TOML string, whatever quoting TOML picks for it.
    let (key, value) = got[0].split_once('=').unwrap();
    assert_eq!(key, "finetune.replay_init");
    let back: toml::Table = toml::from_str(&format!("v = {value}")).unwrap();
    assert_eq!(back["v"].as_str(), Some("/r/p \"q\""));
    // Arrays and numbers keep their TOML form.
    let t: toml::Table =
        toml::from_str("\"sac.features\" = [\"state\", \"action\"]\nlr = 3e-4").unwrap();
    assert_eq!(
        overrides(&t, None),
        ["lr=0.0003", r#"sac.features=["state", "action"]"#]
    );
}

#[test]
fn bad_specs_are_named() {
    // A line a case: what the minimal spec has | what it gets instead | what the error says (`\n`: a newline).
    let cases = r#"
seeds = 2 | seeds = 2\nseedz = 3 | unknown field `seedz`
pretrain = "c" | pretrain = "d" | pretrain "d" is not one of
pretrain = "c" |  | needs `pretrain`
algo = "sac" | algo = "a2c" | `train` takes ppo, sac, ddpg and tdmpc2
command = "train" | command = "finetune" | `init`
walker-run | walker-fly | tasks:
algo = "ppo" | algo = "sgd" | pretrain.c
plan = "p" | plan = "p"\ncompare = [["a", "b"]] | b is not a variant
name = "a" | name = "a b" | names directories
pretrain = "c" | pretrain = "c"\nauto_config = true | auto_config needs a [probe] table
plan = "p" | plan = "p"\npretraining = "everything" | report.pretraining
plan = "p" | plan = "p"\nanchors = "td-mpc" | report.anchors "td-mpc"
command = "train" | command = "peer" | `peer` sb3-sac
command = "train"\nalgo = "sac" | command = "peer"\nalgo = "sb3-sac" | a `peer` runs from scratch
walker-run"] | walker-run"]\ntask_seeds = { "walker-walk" = 3 } | task_seeds: walker-walk
plan = "p" | plan = "p"\nthresholds = { "walker-walk" = [1.0] } | report.thresholds: walker-walk
plan = "p" | plan = "p"\nplots = [{ name = "n", variants = ["z"] }] | report.plots n: z is not a variant"#;
    let cases = cases.lines().skip(1).map(|l| {
        let c: Vec<String> = l.split(" | ").map(|x| x.replace("\\n", "\n")).collect();
        assert_eq!(c.len(), 3, "{l}");
        (c[0].clone(), c[1].clone(), c[2].clone())
    });
    for (from, to, says) in cases {
        let text = MINIMAL.replacen(&from, &to, 1);
        let e = format!(
            "{:#}",
            ExperimentSpec::parse(&text, "spec.toml").unwrap_err()
        );
        assert!(
            e.contains(&says) && e.contains("spec.toml"),
            "{from} -> {to}: {e}"
        );
    }
}
