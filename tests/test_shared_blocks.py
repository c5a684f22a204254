"""The code td3bc_pp.py and bear_pp.py deliberately repeat (each script stands alone) sits between
'# ---- shared: NAME' and '# ---- end shared' markers; the copies must not drift apart."""
import os
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BLOCK = re.compile(r"^# ---- shared: (.*?) -*\n(.*?)^# ---- end shared -*$", re.S | re.M)


def blocks(script):
    with open(os.path.join(ROOT, script)) as f:
        return {name: body for name, body in BLOCK.findall(f.read())}


def test_both_trainers_hold_the_same_shared_blocks():
    td3, bear = blocks("td3bc_pp.py"), blocks("bear_pp.py")
    assert set(td3) == set(bear) and len(td3) >= 2, (sorted(td3), sorted(bear))
    for name in td3:
        assert td3[name] == bear[name], f"shared block '{name}' differs between td3bc_pp.py and bear_pp.py"


def test_every_shared_marker_is_closed():
    for script in ("td3bc_pp.py", "bear_pp.py"):
        with open(os.path.join(ROOT, script)) as f:
            text = f.read()
        assert text.count("# ---- shared: ") == text.count("# ---- end shared") == len(blocks(script)), script
