"""The deploy file: the shipped one validates clean, and each kind of mistake is reported with the
file, the process and the key, so that whoever edits a deploy file on site can fix it unaided."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import pytest

from rampguide import dataflow as dfmod
from rampguide.bus import PUBLISHERS_ENV
from rampguide.supervisor import main_validate
from schemas import topics

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy" / "dataflow.toml"

# Two processes wired by one topic; each broken case below changes one thing.
BASE = """\
site = "t1"

[[process]]
name = "producer"
run = ["{python}", "-c", "pass"]
outputs = ["trajectories"]

[[process]]
name = "consumer"
run = ["{python}", "-c", "pass"]
inputs = ["trajectories"]
"""


def write(tmp_path: Path, text: str, name: str = "flow.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def errors(path: Path, **kw: bool) -> list[str]:
    return [str(p) for p in dfmod.check(path, **kw) if p.severity == "error"]


def test_the_default_deploy_file_validates_clean():
    flow = dfmod.load(DEPLOY)
    assert dfmod.validate(flow) == []
    assert [p.name for p in flow.processes] == ["twin", "guidance", "rsu_gateway", "recorder"]
    assert flow.workdir == ROOT
    twin = flow.process("twin")
    assert twin.command(flow.site)[:3] == [sys.executable, "-m", "sim.twin"]
    assert {e.name for e in twin.outputs} >= {"trajectories", "sim.clock", "health"}


def test_the_camera_deploy_file_validates_clean_with_its_modules():
    flow = dfmod.load(ROOT / "deploy" / "dataflow-cameras.toml")
    assert dfmod.validate(flow, modules=True) == []
    assert flow.process("denoise").command(flow.site)[:3] == [sys.executable, "-m",
                                                              "services.denoise.main"]


def test_the_default_site_matches_the_twins_site_file():
    # The twin publishes under the site file's name: the deploy file must say the same site.
    from rampguide import config

    assert dfmod.load(DEPLOY).site == config.load().site.name


def test_the_base_case_is_valid(tmp_path):
    assert dfmod.check(write(tmp_path, BASE)) == []


BROKEN = {
    "unknown topic": (
        BASE.replace('inputs = ["trajectories"]', 'inputs = ["trajectory"]'),
        ["flow.toml: error: process 'consumer', key 'inputs[0]': unknown topic 'trajectory'; "
         "known topics: ", "trajectories", "obu.instruction"]),
    "missing producer": (
        BASE.replace('inputs = ["trajectories"]', 'inputs = ["trajectories", "guidance"]'),
        ["process 'consumer', key 'inputs[1]': input 'guidance' has no producer",
         "external_inputs"]),
    "type mismatch": (
        BASE.replace('inputs = ["trajectories"]',
                     'inputs = [{ topic = "trajectories", type = "Guidance" }]'),
        ["process 'consumer', key 'inputs[0]': input 'trajectories' expects Guidance, but "
         "'producer' produces Trajectories on it"]),
    "output declared with the wrong type": (
        BASE.replace('outputs = ["trajectories"]',
                     'outputs = [{ topic = "trajectories", type = "SimClock" }]'),
        ["process 'producer', key 'outputs[0]': output 'trajectories' is declared as SimClock, "
         "but the registry carries Trajectories on it"]),
    "unknown type": (
        BASE.replace('inputs = ["trajectories"]',
                     'inputs = [{ topic = "trajectories", type = "Trajectory" }]'),
        ["process 'consumer', key 'inputs[0]': input 'trajectories': type 'Trajectory' is not "
         "a message type; known: ", "Trajectories"]),
    "duplicate name": (
        BASE.replace('name = "consumer"', 'name = "producer"'),
        ["process 'producer', key 'name': duplicate process name 'producer': processes #1 "
         "and #2"]),
    "invalid name": (
        BASE.replace('name = "consumer"', 'name = "Con sumer"'),
        ["process #2, key 'name': = 'Con sumer' is not a valid process name: expected a "
         "lowercase letter"]),
    "bad restart policy": (
        BASE + 'restart = "sometimes"\n',
        ["process 'consumer', key 'restart': = 'sometimes' is not a restart policy; allowed: "
         "always, on-failure, never"]),
    "unknown key": (
        BASE + 'restrat = "never"\n',
        ["process 'consumer', key 'restrat': unknown key 'restrat'; allowed keys: name, run, "
         "args, inputs, outputs, restart, env, zenoh"]),
    "unknown top-level key": (
        'sight = "t2"\n' + BASE,
        ["flow.toml: error: key 'sight': unknown key 'sight'; allowed keys: site, deployment, "
         "workdir, external_inputs, supervisor, defaults, publishers, process"]),
    "publishers of an unknown topic": (
        'site = "t1"\n[publishers]\nguidnce = ["guidance/*"]\n'
        + BASE.replace('site = "t1"\n', ""),
        ["key 'publishers.guidnce': unknown topic 'guidnce'"]),
    "publisher that is not service/instance": (
        'site = "t1"\n[publishers]\nguidance = ["guidance"]\n'
        + BASE.replace('site = "t1"\n', ""),
        ["key 'publishers.guidance': 'guidance' is not 'service/instance'"]),
    "deployment that is not a key chunk": (
        'deployment = "a/b"\n' + BASE,
        ["flow.toml: error: key 'deployment': = 'a/b' must not contain '/' (it becomes a key "
         "chunk)"]),
    "unknown key in an endpoint table": (
        BASE.replace('inputs = ["trajectories"]',
                     'inputs = [{ topic = "trajectories", typ = "Trajectories" }]'),
        ["process 'consumer', key 'inputs[0].typ': unknown key 'typ'; allowed keys: topic, type"]),
    "empty run": (
        BASE.replace('name = "consumer"\nrun = ["{python}", "-c", "pass"]',
                     'name = "consumer"\nrun = []'),
        ["process 'consumer', key 'run': must not be empty"]),
    "missing run": (
        BASE.replace('name = "consumer"\nrun = ["{python}", "-c", "pass"]', 'name = "consumer"'),
        ["process 'consumer', key 'run': missing"]),
    "run of the wrong type": (
        BASE.replace('name = "consumer"\nrun = ["{python}", "-c", "pass"]',
                     'name = "consumer"\nrun = "python -c pass"'),
        ["process 'consumer', key 'run': must be a list of strings, not a string"]),
    "unknown placeholder": (
        BASE.replace('name = "consumer"\nrun = ["{python}"',
                     'name = "consumer"\nrun = ["{pyhton}"'),
        ["process 'consumer', key 'run': unknown placeholder {pyhton}"]),
    "bad TOML": (
        BASE.replace('name = "consumer"', 'name = "consumer'),
        ["flow.toml: error: not valid TOML: ", "(at line 9, column 17)"]),
    "no site": (
        BASE.replace('site = "t1"\n', ""),
        ["key 'site': missing"]),
    "site that cannot be a key chunk": (
        BASE.replace('site = "t1"', 'site = "a/b"'),
        ["key 'site': site 'a/b' must not contain '/'"]),
    "workdir that does not exist": (
        'workdir = "no-such-dir"\n' + BASE,
        ["key 'workdir': ", "no-such-dir is not a directory"]),
    "no process": (
        'site = "t1"\n',
        ["key 'process': no [[process]] tables"]),
    "unknown external input": (
        'external_inputs = ["camera"]\n' + BASE,
        ["key 'external_inputs[0]': unknown topic 'camera'; known topics: "]),
    "unknown selector": (
        BASE.replace('inputs = ["trajectories"]', 'inputs = ["*recrded"]'),
        ["process 'consumer', key 'inputs[0]': unknown selector '*recrded'; selectors: "
         "*recorded"]),
    "selector as an output": (
        BASE.replace('outputs = ["trajectories"]', 'outputs = ["trajectories", "*recorded"]'),
        ["process 'producer', key 'outputs[1]': '*recorded': selectors are for inputs only"]),
    "bad zenoh mode": (
        BASE + '[process.zenoh]\nmode = "server"\n',
        ["process 'consumer', key 'zenoh.mode': = 'server' is not a zenoh mode; allowed: "
         "peer, client, router"]),
    "bad endpoint": (
        BASE + '[process.zenoh]\nconnect = ["127.0.0.1:7447"]\n',
        ["process 'consumer', key 'zenoh.connect': endpoint '127.0.0.1:7447' is not of the "
         "form <protocol>/<address>"]),
    "env value not a string": (
        BASE + '[process.env]\nLEVEL = 3\n',
        ["process 'consumer', key 'env.LEVEL': must be a string, not an integer (3)"]),
    "bad supervisor timing": (
        BASE + '[supervisor]\ngrace_s = -1\n',
        ["key 'supervisor.grace_s': = -1: must be a number of seconds > 0"]),
}


@pytest.mark.parametrize("case", list(BROKEN))
def test_a_broken_dataflow_gives_the_expected_error(tmp_path, case):
    text, expected = BROKEN[case]
    found = errors(write(tmp_path, text))
    assert found, f"{case}: no error"
    joined = "\n".join(found)
    for part in expected:
        assert part in joined, f"{case}: {part!r} not in:\n{joined}"
    assert all(e.startswith(f"{tmp_path / 'flow.toml'}: error: ") for e in found)


def test_every_problem_of_a_file_is_reported_at_once(tmp_path):
    text = BASE.replace('name = "consumer"', 'name = "consumer"\nrestart = "sometimes"\n'
                        'colour = "red"')
    found = errors(write(tmp_path, text))
    assert len(found) == 2
    assert any("restart policy" in e for e in found)
    assert any("unknown key 'colour'" in e for e in found)


def test_a_missing_file_is_named(tmp_path):
    assert errors(tmp_path / "nope.toml") == [f"{tmp_path / 'nope.toml'}: error: no such file"]


def test_an_output_without_consumer_is_a_warning_not_an_error(tmp_path):
    text = BASE.replace('outputs = ["trajectories"]', 'outputs = ["trajectories", "sim.clock"]')
    problems = dfmod.check(write(tmp_path, text))
    assert [str(p) for p in problems] == [
        f"{tmp_path / 'flow.toml'}: warning: process 'producer', key 'outputs[1]': output "
        "'sim.clock' has no consumer in this dataflow"]


def test_an_external_input_needs_no_producer(tmp_path):
    text = 'external_inputs = ["cam.frame"]\n' + BASE + 'inputs = ["trajectories", "cam.frame"]\n'
    text = text.replace('inputs = ["trajectories"]\n', "", 1)
    assert dfmod.check(write(tmp_path, text)) == []


def test_the_recorded_selector_takes_every_recorded_topic_and_needs_no_producers(tmp_path):
    text = BASE.replace('inputs = ["trajectories"]', 'inputs = ["*recorded"]')
    assert dfmod.check(write(tmp_path, text)) == []
    recorded = {t.name for t in topics.TOPICS.values() if t.recorded}
    assert {"trajectories", "guidance", "obu.instruction", "health"} <= recorded
    assert dfmod.SELECTORS["*recorded"]() == tuple(
        t.name for t in topics.TOPICS.values() if t.recorded)


def test_defaults_apply_to_every_process_and_a_process_overrides_them(tmp_path):
    text = """\
site = "t1"
[defaults]
restart = "never"
args = ["--verbose"]
outputs = ["health"]
env = { LEVEL = "info", SHARED = "x" }
zenoh = { mode = "client", connect = ["tcp/127.0.0.1:7447"] }

[[process]]
name = "a"
run = ["{python}", "-m", "mod.{name}"]
args = ["--site-name", "{site}"]
env = { LEVEL = "debug" }
zenoh = { connect = ["tcp/127.0.0.1:7500"], config = "z.json5" }
restart = "always"

[[process]]
name = "b"
run = ["prog"]
inputs = ["health"]
"""
    flow = dfmod.load(write(tmp_path, text))
    a, b = flow.processes
    assert a.command("t1", python="py") == [
        "py", "-m", "mod.a", "--verbose", "--site-name", "t1", "--mode", "client",
        "--connect", "tcp/127.0.0.1:7500", "--zenoh-config", str(tmp_path / "z.json5")]
    assert b.command("t1") == ["prog", "--verbose", "--mode", "client",
                               "--connect", "tcp/127.0.0.1:7447"]
    assert (a.restart, b.restart) == ("always", "never")
    env = a.environment("t1", base={"PATH": "/bin"}, deployment="d1")
    assert env == {"PATH": "/bin", "PYTHONUNBUFFERED": "1", "LEVEL": "debug", "SHARED": "x",
                   "RAMPGUIDE_SITE": "t1", "RAMPGUIDE_DEPLOYMENT": "d1",
                   "RAMPGUIDE_PROCESS": "a"}
    assert [e.name for e in a.outputs] == ["health"]
    assert flow.workdir == tmp_path.resolve()


def test_the_deployment_is_the_files_name_unless_it_names_one(tmp_path):
    path = write(tmp_path, BASE)
    flow = dfmod.load(path)
    assert flow.deployment == path.stem
    named = dfmod.load(write(tmp_path, 'deployment = "north-ramp"\n' + BASE))
    assert named.deployment == "north-ramp"
    p = named.processes[0]
    shaped = dataclasses.replace(p, args=("--out", "out/{deployment}/x"))
    assert named.command(shaped)[-2:] == ["--out", "out/north-ramp/x"]
    assert named.environment(p)["RAMPGUIDE_DEPLOYMENT"] == "north-ramp"
    assert named.with_deployment("demo-7").deployment == "demo-7"
    with pytest.raises(ValueError, match="must not contain"):
        named.with_deployment("a*b")


def test_who_may_publish_comes_from_the_outputs_and_the_publishers_table(tmp_path):
    flow = dfmod.load(write(tmp_path, BASE))
    assert flow.publishers() == {"trajectories": ["producer/*"]}
    assert json.loads(flow.environment(flow.processes[1])[PUBLISHERS_ENV]) == \
        {"trajectories": ["producer/*"]}
    text = ('site = "t1"\nexternal_inputs = ["trajectories"]\n'
            '[publishers]\nguidance = ["guidance/a", "guidance/b"]\n'
            + BASE.replace('site = "t1"\n', ""))
    named = dfmod.load(write(tmp_path, text))
    # an external input is open; the table names who else may publish
    assert named.publishers() == {"guidance": ["guidance/a", "guidance/b"]}
    real = dfmod.load(ROOT / "deploy" / "dataflow.toml")
    pubs = real.publishers()
    assert pubs["guidance"] == ["guidance/a", "guidance/b"] and pubs["trajectories"] == ["twin/*"]
    assert "operator/*" in pubs["control"]


def test_check_modules_names_the_process_whose_module_is_missing(tmp_path):
    text = BASE.replace('run = ["{python}", "-c", "pass"]\noutputs',
                        'run = ["{python}", "-m", "json.tool"]\noutputs')
    text = text.replace('run = ["{python}", "-c", "pass"]\ninputs',
                        'run = ["{python}", "-m", "rampguide.no_such_module"]\ninputs')
    path = write(tmp_path, text)
    assert errors(path) == []
    found = errors(path, modules=True)
    assert len(found) == 1
    assert "process 'consumer', key 'run': module 'rampguide.no_such_module' not found" in found[0]


def test_check_modules_reports_a_missing_program(tmp_path):
    text = BASE.replace('name = "consumer"\nrun = ["{python}"',
                        'name = "consumer"\nrun = ["no-such-program-rampguide"')
    found = errors(write(tmp_path, text), modules=True)
    assert found == [f"{tmp_path / 'flow.toml'}: error: process 'consumer', key 'run': program "
                     "'no-such-program-rampguide' not found"]


def test_main_validate_prints_the_wiring_or_the_problems(tmp_path, capsys):
    assert main_validate(DEPLOY) == 0
    out = capsys.readouterr().out
    assert "valid: site 'paper-single-lane', 4 process(es), 0 warning(s)" in out
    assert "twin" in out and "in: obu.instruction" in out

    bad = write(tmp_path, BASE.replace('inputs = ["trajectories"]', 'inputs = ["guidance"]'))
    assert main_validate(bad) == 2
    captured = capsys.readouterr()
    assert "input 'guidance' has no producer" in captured.err
    assert "1 error(s)" in captured.err and captured.out == ""
