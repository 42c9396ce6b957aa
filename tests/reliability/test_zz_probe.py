import sys
sys.path.insert(0, "/tmp/relx")
from tests.reliability import test_kill_resume as t
def test_probe(stage_argv, tmp_path):
    t.PLANS["sft"].patches = (("rlhf.engine", "MetricsLogger", "nokeep:NoKeep"),)
    r = t.kill_and_resume("sft", stage_argv["sft"], [t.MODEL], tmp_path, 0)
    print("PROBE", r)
