"""bsp's Playground task names -> Playground's registry names, for playground_reference.py and playground_bench.py."""

TASKS = {
    "playground-walker-stand": "WalkerStand",
    "playground-walker-walk": "WalkerWalk",
    "playground-walker-run": "WalkerRun",
    "playground-humanoid-stand": "HumanoidStand",
    "playground-humanoid-walk": "HumanoidWalk",
    "playground-humanoid-run": "HumanoidRun",
    "playground-cheetah-run": "CheetahRun",
}
