"""Complete the config.json of runs made before a flag existed, once, with the value those runs used.

td3bc_pp.py and bear_pp.py resume with the flags saved in checkpoint.pt; a checkpoint from before that
takes them from config.json, which must then hold every flag. Runs older than a flag lack it: this adds
each missing flag with the value the run had (OLD_VALUES where that was not the flag's default today).
It rewrites only files that lack a flag, keeps every other key as it was, and says what it changed.

    python benchmarks/migrate_configs.py                   # the project's committed runs (docs/, investigations/)
    python benchmarks/migrate_configs.py runs/*/config.json
"""
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import bear_pp  # noqa: E402
import td3bc_pp  # noqa: E402

# What a run made before the flag existed did, where that differs from the default today: bear_pp.py used
# PyTorch's default initialisation before --init; both used double backward before --gp-closed-form.
OLD_VALUES = {"td3bc_pp": {"gp_closed_form": False}, "bear_pp": {"init": "torch", "gp_closed_form": False}}


def migrate(path):
    """The flags added to `path` ({} when it lacks none or is no trainer's config.json)."""
    with open(path) as f:
        text = f.read()
    config = json.loads(text)
    if not isinstance(config, dict) or "algo" not in config:
        return {}
    trainer = bear_pp if "mmd_sigma" in config else td3bc_pp  # a flag only bear_pp.py has
    defaults = {**vars(trainer.parse_args([])), **OLD_VALUES[trainer.__name__]}
    added = {k: v for k, v in defaults.items() if k not in config}
    if added:
        tmp = f"{path}.{os.getpid()}.tmp"
        with open(tmp, "w") as f:
            f.write(json.dumps({**config, **added}, indent=2) + ("\n" if text.endswith("\n") else ""))
        os.replace(tmp, path)
    return added


def main(paths):
    if not paths:
        listed = subprocess.run(["git", "ls-files", "docs/**/config.json", "investigations/**/config.json"],
                                cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
        paths = [os.path.join(ROOT, p) for p in listed]
    changed = 0
    for path in paths:
        added = migrate(path)
        if added:
            changed += 1
            print(f"{os.path.relpath(path, ROOT)}: added {added}")
    print(f"{changed} of {len(paths)} config.json files completed")


if __name__ == "__main__":
    main(sys.argv[1:])
