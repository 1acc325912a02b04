//! Every preset configuration the commands start from, in one table: `configs/<kind>/<name>.toml`, compiled in.
//! The kinds: `ppo`, `sac`, `ddpg` and `tdmpc2` (`bsp train --algo`), `finetune`, `finetune/sac` and
//! `finetune/ddpg` (`bsp finetune`, stage 2 with the DPT actor), `pretrain` (`bsp pretrain`, by body). A task or
//! body of MuJoCo Playground's takes its dm_control twin's ([`bsp_env::preset_name`]).

/// `(kind, name, TOML)`.
const PRESETS: &[(&str, &str, &str)] = &[
    (
        "ppo",
        "walker-run",
        include_str!("../../../configs/ppo/walker-run.toml"),
    ),
    (
        "ppo",
        "walker-stand",
        include_str!("../../../configs/ppo/walker-stand.toml"),
    ),
    (
        "ppo",
        "walker-walk",
        include_str!("../../../configs/ppo/walker-walk.toml"),
    ),
    (
        "sac",
        "cheetah-run",
        include_str!("../../../configs/sac/cheetah-run.toml"),
    ),
    (
        "sac",
        "humanoid-stand",
        include_str!("../../../configs/sac/humanoid-stand.toml"),
    ),
    (
        "sac",
        "walker-run",
        include_str!("../../../configs/sac/walker-run.toml"),
    ),
    (
        "sac",
        "walker-stand",
        include_str!("../../../configs/sac/walker-stand.toml"),
    ),
    (
        "sac",
        "walker-walk",
        include_str!("../../../configs/sac/walker-walk.toml"),
    ),
    (
        "ddpg",
        "walker-stand",
        include_str!("../../../configs/ddpg/walker-stand.toml"),
    ),
    (
        "tdmpc2",
        "walker-run",
        include_str!("../../../configs/tdmpc2/walker-run.toml"),
    ),
    (
        "tdmpc2",
        "walker-stand",
        include_str!("../../../configs/tdmpc2/walker-stand.toml"),
    ),
    (
        "tdmpc2",
        "walker-walk",
        include_str!("../../../configs/tdmpc2/walker-walk.toml"),
    ),
    (
        "finetune",
        "walker-run",
        include_str!("../../../configs/finetune/walker-run.toml"),
    ),
    (
        "finetune",
        "walker-stand",
        include_str!("../../../configs/finetune/walker-stand.toml"),
    ),
    (
        "finetune",
        "walker-walk",
        include_str!("../../../configs/finetune/walker-walk.toml"),
    ),
    (
        "finetune/sac",
        "cheetah-run",
        include_str!("../../../configs/finetune/sac/cheetah-run.toml"),
    ),
    (
        "finetune/sac",
        "humanoid-stand",
        include_str!("../../../configs/finetune/sac/humanoid-stand.toml"),
    ),
    (
        "finetune/sac",
        "walker-run",
        include_str!("../../../configs/finetune/sac/walker-run.toml"),
    ),
    (
        "finetune/sac",
        "walker-stand",
        include_str!("../../../configs/finetune/sac/walker-stand.toml"),
    ),
    (
        "finetune/sac",
        "walker-walk",
        include_str!("../../../configs/finetune/sac/walker-walk.toml"),
    ),
    (
        "finetune/ddpg",
        "humanoid-stand",
        include_str!("../../../configs/finetune/ddpg/humanoid-stand.toml"),
    ),
    (
        "finetune/ddpg",
        "walker-stand",
        include_str!("../../../configs/finetune/ddpg/walker-stand.toml"),
    ),
    (
        "pretrain",
        "cheetah",
        include_str!("../../../configs/pretrain/cheetah.toml"),
    ),
    (
        "pretrain",
        "humanoid",
        include_str!("../../../configs/pretrain/humanoid.toml"),
    ),
    (
        "pretrain",
        "walker",
        include_str!("../../../configs/pretrain/walker.toml"),
    ),
];

/// The preset of `kind` for a task or body, if there is one.
pub fn preset(kind: &str, name: &str) -> Option<&'static str> {
    let name = bsp_env::preset_name(name);
    PRESETS
        .iter()
        .find(|(k, n, _)| *k == kind && *n == name)
        .map(|(_, _, text)| *text)
}

/// The names that have a preset of `kind` (for error messages).
pub fn names(kind: &str) -> Vec<&'static str> {
    PRESETS
        .iter()
        .filter(|(k, _, _)| *k == kind)
        .map(|(_, n, _)| *n)
        .collect()
}

#[cfg(test)]
mod tests {
    /// Every preset file under configs/ is in the table, and every entry parses as TOML.
    #[test]
    fn the_table_holds_every_preset_file() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
        // configs/experiments/ holds experiment specs, not presets, and so does configs/main.toml (the main job's).
        let mut files = Vec::new();
        let mut stack = vec![root.clone()];
        while let Some(d) = stack.pop() {
            for e in std::fs::read_dir(&d).unwrap() {
                let p = e.unwrap().path();
                if p.is_dir() {
                    if p.file_name().is_some_and(|n| n != "experiments") {
                        stack.push(p);
                    }
                } else if p.extension().is_some_and(|x| x == "toml") && p != root.join("main.toml")
                {
                    let rel = p.strip_prefix(&root).unwrap().with_extension("");
                    files.push(rel.to_string_lossy().replace('\\', "/"));
                }
            }
        }
        files.sort();
        let mut table: Vec<String> = super::PRESETS
            .iter()
            .map(|(k, n, _)| format!("{k}/{n}"))
            .collect();
        table.sort();
        assert_eq!(files, table);
        for (k, n, text) in super::PRESETS {
            toml::from_str::<toml::Table>(text).unwrap_or_else(|e| panic!("{k}/{n}: {e}"));
        }
    }
}
