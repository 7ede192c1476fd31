"""The deploy file: what runs on a site, what each process consumes and produces, and how.

What runs is data: one TOML file declares every process of a deployment, and the supervisor
(rampguide/supervisor.py) starts exactly those and nothing else. Because the wiring is written
down, it can be checked before anything starts, against the one topic registry
(schemas/topics.py): a topic name with a typo, an input nobody produces or a process expecting a
different message type than its producer sends are errors at `rampguide validate`, not a
subscriber that silently never hears anything at 3 a.m. on the roadside. The check reads only the
file and the registry; it never imports the services, which may not even be installed on the
machine that validates.

Format
------
::

    site = "paper-single-lane"   # the site every process serves (a key chunk)
    deployment = "closed-loop"   # the deployment its processes join (a key chunk; default:
                                 # the file's name without .toml); `rampguide run --deployment`
                                 # overrides it
    workdir = ".."               # children's working directory, relative to this file
                                 # (default: the folder of this file)
    external_inputs = []         # topics fed from outside the dataflow (e.g. "cam.frame" from
                                 # camera boxes): inputs on them need no producer here

    [publishers]                 # optional: who may publish a topic, as 'service/instance'
    guidance = ["guidance/a", "guidance/b"]   # patterns (fnmatch); default: below

    [supervisor]                 # optional; seconds
    grace_s = 5.0                # between SIGTERM and SIGKILL at shutdown
    backoff_initial_s = 0.5      # delay before the first restart after a failure
    backoff_max_s = 30.0         # the delay doubles per quick failure up to this
    stable_after_s = 10.0        # a process up this long starts over at backoff_initial_s

    [defaults]                   # what every process gets unless it says otherwise
    restart = "on-failure"       # always | on-failure | never
    args = []                    # put between run and the process's own args
    outputs = ["health"]         # added to every process's outputs (a Bus sends heartbeats)
    [defaults.env]               # merged under every process's env
    [defaults.zenoh]             # mode, connect, listen, config: passed as the
                                 # --mode/--connect/--listen/--zenoh-config options of
                                 # rampguide.bus.add_zenoh_args; empty: the loopback default

    [[process]]
    name = "twin"                # [a-z][a-z0-9_-]*, unique: also the log file <name>.log
    run = ["{python}", "-m", "sim.twin"]
    args = ["--seed", "1"]
    inputs = ["obu.instruction"]
    outputs = ["trajectories", "sim.clock"]
    restart = "on-failure"
    [process.env]                # strings only
    [process.zenoh]              # per key, replaces the value of [defaults.zenoh]

Inputs and outputs name registry topics (`schemas.topics.TOPICS` and `LIVELINESS`). An entry is
either the name or a table that also states the message type the process's code works with,
`{ topic = "trajectories", type = "Trajectories" }`: the type is then checked against the
registry and against the producers, the one place where a process's expectation and its
producers' output can disagree. An input may also be the selector `"*recorded"`: every topic
the registry marks as recorded. It is meant for the recorder, which subscribes to the site's
whole key space and stores what arrives, so the topics it selects need no producer (a closed loop
in simulation has no cameras), whereas a named input without a producer is an error. An output
nobody consumes is a warning: it may be there for a tool outside the dataflow.

The command of a process is run + defaults.args + args + the zenoh options. In run and args,
`{python}` is the interpreter running the supervisor, `{site}` the site, `{deployment}` the
deployment and `{name}` the process name; other braces are left alone (`python -c` code uses
them). Each child also gets RAMPGUIDE_SITE, RAMPGUIDE_DEPLOYMENT (rampguide/bus.py: the bus
namespace it joins), RAMPGUIDE_PROCESS and, unless the file sets it, PYTHONUNBUFFERED=1 (so its
log file is current when it crashes) in its environment. Two deployments on one host never hear
each other; the same deployment is not started twice (rampguide/supervisor.py).

Who may publish what: a process publishes as `<name>/<instance>` (its name is its service's bus
name), and the subscribers of a deployment take a topic only from the processes whose outputs
name it (`<name>/*`; on `control` also the operator's tools, `operator/*`), or from the sources
the `[publishers]` table lists for it; a topic in external_inputs is open unless the table names
it. The supervisor hands the list to its children (RAMPGUIDE_PUBLISHERS, rampguide/bus.py),
whose buses drop and count (`unauthorised`) a message from any other source. A source is what
the publisher's bus says it is: this stops a stray or misconfigured instance on the bus, not one
that lies about its name (for that, Zenoh's own authentication: docs/LIVE.md, *Security*).

Errors name the file, the process and the key. `load` rejects what can be seen in one key alone
(bad TOML, unknown keys, wrong types and values) and reports every such problem at once;
`validate` checks the relations (unique names, topics, producers, types, consumers).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import subprocess
import sys
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal

from rampguide.bus import DEPLOYMENT_ENV, MODES, PUBLISHERS_ENV, namespace
from rampguide.config import ConfigError
from schemas import messages, topics

__all__ = [
    "PLACEHOLDERS",
    "RESTART_POLICIES",
    "SELECTORS",
    "Dataflow",
    "DataflowError",
    "Endpoint",
    "Problem",
    "Process",
    "SupervisorOptions",
    "ZenohOptions",
    "check",
    "check_modules",
    "default_deployment",
    "load",
    "loads",
    "validate",
]

RESTART_POLICIES = ("always", "on-failure", "never")
PLACEHOLDERS = ("{python}", "{site}", "{deployment}", "{name}")
NAME_RE = re.compile(r"[a-z][a-z0-9_-]{0,63}")
NAME_RULE = "a lowercase letter, then up to 63 lowercase letters, digits, '_' or '-'"

_TOP_KEYS = ("site", "deployment", "workdir", "external_inputs", "supervisor", "defaults",
             "publishers", "process")
_SUPERVISOR_KEYS = ("grace_s", "backoff_initial_s", "backoff_max_s", "stable_after_s")
_DEFAULT_KEYS = ("restart", "args", "outputs", "env", "zenoh")
_PROCESS_KEYS = ("name", "run", "args", "inputs", "outputs", "restart", "env", "zenoh")
_ZENOH_KEYS = ("mode", "connect", "listen", "config")
_ENDPOINT_KEYS = ("topic", "type")


def _recorded() -> tuple[str, ...]:
    return tuple(t.name for t in topics.TOPICS.values() if t.recorded)


# Selectors are resolved against the registry when validating, so a topic added to the registry
# is recorded without touching any deploy file.
SELECTORS = MappingProxyType({"*recorded": _recorded})


class DataflowError(ConfigError):
    """A deploy file that cannot be read or that does not validate; carries every problem found,
    so one run of validate shows them all."""

    def __init__(self, problems: Iterable[Problem]) -> None:
        self.problems = list(problems)
        super().__init__("\n".join(str(p) for p in self.problems))


@dataclasses.dataclass(frozen=True)
class Problem:
    """One finding. process is the process name, or '#n' (1-based) for a [[process]] table
    without a valid name; key is the key inside the process (or the file) it is about."""

    severity: Literal["error", "warning"]
    file: str
    process: str | None
    key: str | None
    message: str

    def __str__(self) -> str:
        where = []
        if self.process is not None:
            where.append(f"process {self.process}" if self.process.startswith("#")
                         else f"process '{self.process}'")
        if self.key is not None:
            where.append(f"key '{self.key}'")
        prefix = ", ".join(where)
        return f"{self.file}: {self.severity}: {prefix + ': ' if prefix else ''}{self.message}"


@dataclasses.dataclass(frozen=True)
class Endpoint:
    """One entry of inputs or outputs. name is a topic or a selector ('*recorded'); type_name
    the message type the process states (None: whatever the registry says); key where it was
    written (e.g. 'inputs[1]', 'defaults.outputs[0]')."""

    name: str
    type_name: str | None = None
    key: str = ""

    @property
    def is_selector(self) -> bool:
        return self.name.startswith("*")


@dataclasses.dataclass(frozen=True)
class ZenohOptions:
    mode: str | None = None
    connect: tuple[str, ...] | None = None
    listen: tuple[str, ...] | None = None
    config: str | None = None

    def merged(self, over: ZenohOptions) -> ZenohOptions:
        """These options with every key that over sets replaced."""
        return ZenohOptions(*(getattr(over, f.name) if getattr(over, f.name) is not None
                              else getattr(self, f.name) for f in dataclasses.fields(self)))

    def args(self) -> list[str]:
        """As the command-line options of rampguide.bus.add_zenoh_args."""
        out: list[str] = []
        if self.mode is not None:
            out += ["--mode", self.mode]
        for e in self.connect or ():
            out += ["--connect", e]
        for e in self.listen or ():
            out += ["--listen", e]
        if self.config is not None:
            out += ["--zenoh-config", self.config]
        return out


@dataclasses.dataclass(frozen=True)
class SupervisorOptions:
    grace_s: float = 5.0
    backoff_initial_s: float = 0.5
    backoff_max_s: float = 30.0
    stable_after_s: float = 10.0


@dataclasses.dataclass(frozen=True)
class Process:
    """One process with the defaults already applied (args, outputs, env, zenoh, restart)."""

    name: str
    run: tuple[str, ...]
    args: tuple[str, ...] = ()
    inputs: tuple[Endpoint, ...] = ()
    outputs: tuple[Endpoint, ...] = ()
    restart: str = "on-failure"
    env: Mapping[str, str] = dataclasses.field(default_factory=dict)
    zenoh: ZenohOptions = ZenohOptions()

    def command(self, site: str, python: str = sys.executable, deployment: str = ""
                ) -> list[str]:
        values = {"{python}": python, "{site}": site, "{deployment}": deployment,
                  "{name}": self.name}
        pattern = re.compile("|".join(re.escape(p) for p in PLACEHOLDERS))
        return [pattern.sub(lambda hit: values[hit.group(0)], part)
                for part in (*self.run, *self.args)] + self.zenoh.args()

    def environment(self, site: str, base: Mapping[str, str] | None = None,
                    deployment: str = "") -> dict[str, str]:
        env = dict(os.environ if base is None else base)
        env["PYTHONUNBUFFERED"] = "1"
        env.update(self.env)
        env["RAMPGUIDE_SITE"] = site
        env[DEPLOYMENT_ENV] = deployment
        env["RAMPGUIDE_PROCESS"] = self.name
        return env


@dataclasses.dataclass(frozen=True)
class Dataflow:
    site: str
    processes: tuple[Process, ...]
    deployment: str = "dataflow"
    workdir: Path = Path(".")
    external_inputs: tuple[str, ...] = ()
    supervisor: SupervisorOptions = SupervisorOptions()
    publishers_table: Mapping[str, tuple[str, ...]] = dataclasses.field(default_factory=dict)
    file: str = "<dataflow>"
    text: str = ""

    def with_deployment(self, deployment: str) -> Dataflow:
        """The same dataflow in another deployment (a ValueError if it cannot be one)."""
        namespace(deployment or "-")
        if not deployment:
            raise ValueError("deployment must not be empty")
        return dataclasses.replace(self, deployment=deployment)

    def command(self, p: Process) -> list[str]:
        return p.command(self.site, deployment=self.deployment)

    def environment(self, p: Process) -> dict[str, str]:
        env = p.environment(self.site, deployment=self.deployment)
        env[PUBLISHERS_ENV] = json.dumps(self.publishers(), sort_keys=True)
        return env

    def publishers(self) -> dict[str, list[str]]:
        """Who may publish each topic (the module docstring): topic -> source patterns."""
        out: dict[str, set[str]] = {}
        for p in self.processes:
            for e in p.outputs:
                if not e.is_selector and e.name in topics.TOPICS:
                    out.setdefault(e.name, set()).add(f"{p.name}/*")
        if "control" in out:
            out["control"].add("operator/*")
        for name in self.external_inputs:
            out.pop(name, None)
        result = {k: sorted(v) for k, v in out.items()}
        result.update({k: list(v) for k, v in self.publishers_table.items()})
        return result

    def process(self, name: str) -> Process:
        for p in self.processes:
            if p.name == name:
                return p
        raise KeyError(f"{self.file}: no process '{name}'; processes: "
                       f"{', '.join(p.name for p in self.processes)}")


# ---------------------------------------------------------------------------------------------
# Loading


def default_deployment(file: str) -> str:
    """A deploy file's deployment when it names none: its name without the extension, made a
    key chunk ("dataflow" for text without a file)."""
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "-", Path(file).stem).strip("-.")
    return stem or "dataflow"


def load(path: Path | str) -> Dataflow:
    """Read and parse a deploy file; DataflowError with every problem of its keys."""
    file = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DataflowError([Problem("error", file, None, None, "no such file")]) from None
    except (OSError, UnicodeDecodeError) as err:
        raise DataflowError([Problem("error", file, None, None, f"cannot read: {err}")]) from None
    return loads(text, file, base_dir=Path(path).parent)


def loads(text: str, file: str = "<dataflow>", *, base_dir: Path | str | None = None
          ) -> Dataflow:
    """Parse deploy file text; file names it in errors, base_dir anchors workdir and relative
    zenoh config paths (default: the current directory)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise DataflowError([Problem("error", file, None, None, f"not valid TOML: {err}")]
                            ) from None
    reader = _Reader(file, Path(base_dir) if base_dir is not None else Path("."))
    flow = reader.dataflow(data, text)
    if reader.problems:
        raise DataflowError(reader.problems)
    assert flow is not None
    return flow


_MISSING = object()


class _Reader:
    """Turns the TOML tables into the model, collecting problems instead of stopping at the
    first, so that a file with three mistakes takes one round of fixing, not three."""

    def __init__(self, file: str, base_dir: Path) -> None:
        self.file = file
        self.base_dir = base_dir
        self.problems: list[Problem] = []

    def error(self, process: str | None, key: str | None, message: str) -> None:
        self.problems.append(Problem("error", self.file, process, key, message))

    def table(self, value: Any, allowed: tuple[str, ...], process: str | None,
              where: str | None) -> dict[str, Any]:
        if not isinstance(value, dict):
            self.error(process, where, f"must be a table, not {_kind(value)}")
            return {}
        for k in value:
            if k not in allowed:
                inside = f"{where}.{k}" if where else k
                self.error(process, inside, f"unknown key '{k}'; allowed keys: "
                           f"{', '.join(allowed)}")
        return {k: v for k, v in value.items() if k in allowed}

    def string(self, value: Any, process: str | None, key: str) -> str | None:
        if not isinstance(value, str):
            self.error(process, key, f"must be a string, not {_kind(value)}")
            return None
        return value

    def strings(self, value: Any, process: str | None, key: str) -> tuple[str, ...] | None:
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            self.error(process, key, f"must be a list of strings, not {_describe(value)}")
            return None
        return tuple(value)

    def seconds(self, value: Any, key: str) -> float | None:
        if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0 \
                or value == float("inf"):
            self.error(None, key, f"= {value!r}: must be a number of seconds > 0")
            return None
        return float(value)

    def restart(self, value: Any, process: str | None, key: str) -> str | None:
        if value not in RESTART_POLICIES:
            self.error(process, key, f"= {value!r} is not a restart policy; allowed: "
                       f"{', '.join(RESTART_POLICIES)}")
            return None
        return value

    def env(self, value: Any, process: str | None, key: str) -> dict[str, str]:
        if not isinstance(value, dict):
            self.error(process, key, f"must be a table of strings, not {_kind(value)}")
            return {}
        out = {}
        for k, v in value.items():
            if not k or "=" in k or "\0" in k:
                self.error(process, f"{key}.{k}", "is not a valid environment variable name")
            elif not isinstance(v, str) or "\0" in v:
                self.error(process, f"{key}.{k}", f"must be a string, not {_describe(v)}")
            else:
                out[k] = v
        return out

    def endpoints(self, value: Any, process: str | None, key: str) -> tuple[Endpoint, ...]:
        if not isinstance(value, list):
            self.error(process, key, f"must be a list of topic names, not {_kind(value)}")
            return ()
        out = []
        for i, item in enumerate(value):
            where = f"{key}[{i}]"
            if isinstance(item, str):
                out.append(Endpoint(item, None, where))
            elif isinstance(item, dict):
                entry = self.table(item, _ENDPOINT_KEYS, process, where)
                name = entry.get("topic", _MISSING)
                if name is _MISSING:
                    self.error(process, where, "missing key 'topic'")
                    continue
                name = self.string(name, process, f"{where}.topic")
                type_name = entry.get("type")
                if type_name is not None:
                    type_name = self.string(type_name, process, f"{where}.type")
                if name is not None:
                    out.append(Endpoint(name, type_name, where))
            else:
                self.error(process, where, "must be a topic name or a table {topic = ..., "
                           f"type = ...}}, not {_describe(item)}")
        return tuple(out)

    def zenoh(self, value: Any, process: str | None, key: str) -> ZenohOptions:
        t = self.table(value, _ZENOH_KEYS, process, key)
        mode = t.get("mode")
        if mode is not None and mode not in MODES:
            self.error(process, f"{key}.mode", f"= {mode!r} is not a zenoh mode; allowed: "
                       f"{', '.join(MODES)}")
            mode = None
        lists: dict[str, tuple[str, ...] | None] = {}
        for name in ("connect", "listen"):
            v = t.get(name)
            lists[name] = None
            if v is None:
                continue
            endpoints = self.strings(v, process, f"{key}.{name}")
            if endpoints is None:
                continue
            bad = [e for e in endpoints if "/" not in e]
            if bad:
                self.error(process, f"{key}.{name}", f"endpoint {bad[0]!r} is not of the form "
                           "<protocol>/<address>, e.g. tcp/127.0.0.1:7447")
                continue
            lists[name] = endpoints
        config = t.get("config")
        if config is not None:
            config = self.string(config, process, f"{key}.config")
            if config is not None:
                config = str(self.base_dir / config)
        return ZenohOptions(mode, lists["connect"], lists["listen"], config)

    def dataflow(self, data: dict[str, Any], text: str) -> Dataflow | None:
        top = self.table(data, _TOP_KEYS, None, None)
        site = top.get("site", _MISSING)
        if site is _MISSING:
            self.error(None, "site", "missing: the site every process serves, e.g. "
                       "site = \"paper-single-lane\"")
            site = None
        else:
            site = self.string(site, None, "site")
            if site is not None:
                try:
                    topics.site_wildcard(site)
                except ValueError as err:
                    self.error(None, "site", f"{err} (it becomes a key chunk)")
        deployment = default_deployment(self.file)
        if "deployment" in top:
            d_name = self.string(top["deployment"], None, "deployment")
            if d_name is not None:
                why = "must not be empty" if not d_name else topics.bad_chunk(d_name)
                if why:
                    self.error(None, "deployment", f"= {d_name!r} {why} (it becomes a key "
                               "chunk)")
                else:
                    deployment = d_name
        workdir = self.base_dir.resolve()
        if "workdir" in top:
            w = self.string(top["workdir"], None, "workdir")
            if w is not None:
                workdir = (self.base_dir / w).resolve()
        external = self.strings(top.get("external_inputs", []), None, "external_inputs") or ()

        publishers: dict[str, tuple[str, ...]] = {}
        pub_raw = top.get("publishers", {})
        if not isinstance(pub_raw, dict):
            self.error(None, "publishers", "must be a table: topic = [\"service/instance\", ...]")
            pub_raw = {}
        for name, value in pub_raw.items():
            if name not in topics.TOPICS:
                self.error(None, f"publishers.{name}", f"unknown topic {name!r}; known: "
                           f"{', '.join(sorted(topics.TOPICS))}")
                continue
            sources = self.strings(value, None, f"publishers.{name}")
            if sources is None:
                continue
            bad = [x for x in sources if x.count("/") != 1 or not all(x.split("/"))]
            if bad:
                self.error(None, f"publishers.{name}", f"{bad[0]!r} is not 'service/instance' "
                           "(a pattern: 'guidance/*')")
                continue
            publishers[name] = sources
        sup = self.table(top.get("supervisor", {}), _SUPERVISOR_KEYS, None, "supervisor")
        sup_values = {k: self.seconds(v, f"supervisor.{k}") for k, v in sup.items()}
        options = SupervisorOptions(**{k: v for k, v in sup_values.items() if v is not None})
        if options.backoff_max_s < options.backoff_initial_s:
            self.error(None, "supervisor.backoff_max_s", f"= {options.backoff_max_s:g} is less "
                       f"than supervisor.backoff_initial_s = {options.backoff_initial_s:g}")

        d = self.table(top.get("defaults", {}), _DEFAULT_KEYS, None, "defaults")
        d_restart = self.restart(d.get("restart", "on-failure"), None, "defaults.restart")
        d_args = self.strings(d.get("args", []), None, "defaults.args") or ()
        d_outputs = self.endpoints(d.get("outputs", []), None, "defaults.outputs")
        d_env = self.env(d.get("env", {}), None, "defaults.env")
        d_zenoh = self.zenoh(d.get("zenoh", {}), None, "defaults.zenoh")

        raw = top.get("process", _MISSING)
        if raw is _MISSING or raw == []:
            self.error(None, "process", "no [[process]] tables: a dataflow runs at least one "
                       "process")
            raw = []
        elif not isinstance(raw, list) or not all(isinstance(p, dict) for p in raw):
            self.error(None, "process", "must be an array of tables, written [[process]]")
            raw = []
        processes = []
        for i, table in enumerate(raw):
            p = self.process(i, table, d_restart or "on-failure", d_args, d_outputs, d_env,
                             d_zenoh)
            if p is not None:
                processes.append(p)
        if site is None or self.problems:
            return None
        return Dataflow(site=site, processes=tuple(processes), deployment=deployment,
                        publishers_table=publishers, workdir=workdir,
                        external_inputs=external, supervisor=options, file=self.file, text=text)

    def process(self, index: int, table: dict[str, Any], d_restart: str,
                d_args: tuple[str, ...], d_outputs: tuple[Endpoint, ...], d_env: dict[str, str],
                d_zenoh: ZenohOptions) -> Process | None:
        label = f"#{index + 1}"
        name = table.get("name", _MISSING)
        if name is _MISSING:
            self.error(label, "name", "missing: every process needs a name")
        elif not isinstance(name, str) or not NAME_RE.fullmatch(name):
            self.error(label, "name", f"= {name!r} is not a valid process name: expected "
                       f"{NAME_RULE}")
        else:
            label = name
        t = self.table(table, _PROCESS_KEYS, label, None)
        errors_before = len(self.problems)
        run = t.get("run", _MISSING)
        if run is _MISSING:
            self.error(label, "run", "missing: the command to start, e.g. run = [\"{python}\", "
                       "\"-m\", \"package.module\"]")
            run = ()
        else:
            run = self.strings(run, label, "run") or ()
            if not run and isinstance(t["run"], list):
                self.error(label, "run", "must not be empty: it is the command to start")
            elif run and not run[0]:
                self.error(label, "run", "the program (run[0]) must not be an empty string")
            elif run and re.fullmatch(r"\{\w+\}", run[0]) and run[0] not in PLACEHOLDERS:
                self.error(label, "run", f"unknown placeholder {run[0]}; placeholders: "
                           f"{', '.join(PLACEHOLDERS)}")
        args = self.strings(t.get("args", []), label, "args") or ()
        inputs = self.endpoints(t.get("inputs", []), label, "inputs")
        outputs = self.endpoints(t.get("outputs", []), label, "outputs")
        restart = self.restart(t.get("restart", d_restart), label, "restart")
        env = self.env(t.get("env", {}), label, "env")
        zenoh = self.zenoh(t.get("zenoh", {}), label, "zenoh")
        if len(self.problems) > errors_before or label.startswith("#"):
            return None
        named = {o.name for o in outputs}
        return Process(
            name=label, run=tuple(run), args=(*d_args, *args), inputs=inputs,
            outputs=outputs + tuple(o for o in d_outputs if o.name not in named),
            restart=restart or d_restart, env=MappingProxyType({**d_env, **env}),
            zenoh=d_zenoh.merged(zenoh))


def _kind(value: Any) -> str:
    return {dict: "a table", list: "a list", str: "a string", bool: "a boolean", int: "an integer",
            float: "a number"}.get(type(value), type(value).__name__)


def _describe(value: Any) -> str:
    return f"{_kind(value)} ({value!r})" if not isinstance(value, dict) else "a table"


# ---------------------------------------------------------------------------------------------
# Validation


def _registry() -> dict[str, topics.Topic]:
    return {**topics.TOPICS, **topics.LIVELINESS}


def _type_names() -> dict[str, type]:
    out: dict[str, type] = {t.__name__: t for t in messages.MESSAGE_TYPES}
    for t in _registry().values():
        if t.type is not None:
            out.setdefault(t.type.__name__, t.type)
    return out


def _type_label(topic: topics.Topic) -> str:
    return topic.type.__name__ if topic.type is not None else "no payload (a liveliness token)"


def validate(flow: Dataflow, *, modules: bool = False) -> list[Problem]:
    """The relations of a loaded dataflow: errors first, then warnings. modules=True also
    checks that the program of every process exists and that `python -m X` targets can be
    found (it starts the interpreter, but imports only the parent packages of X)."""
    registry = _registry()
    known = ", ".join(sorted(registry))
    type_names = _type_names()
    problems: list[Problem] = []

    def error(process: str | None, key: str | None, message: str) -> None:
        problems.append(Problem("error", flow.file, process, key, message))

    def warning(process: str | None, key: str | None, message: str) -> None:
        problems.append(Problem("warning", flow.file, process, key, message))

    seen: dict[str, int] = {}
    for i, p in enumerate(flow.processes):
        if p.name in seen:
            error(p.name, "name", f"duplicate process name '{p.name}': processes #{seen[p.name]} "
                  f"and #{i + 1} have it; names must be unique")
        else:
            seen[p.name] = i + 1

    if not flow.workdir.is_dir():
        error(None, "workdir", f"{flow.workdir} is not a directory: the processes would have "
              "nowhere to start")

    external = set()
    for i, name in enumerate(flow.external_inputs):
        if name not in registry:
            error(None, f"external_inputs[{i}]", f"unknown topic '{name}'; known topics: {known}")
        else:
            external.add(name)

    def declared_type(p: Process, ep: Endpoint, topic: topics.Topic, role: str) -> str | None:
        """The type the endpoint states, if it is a known type name."""
        if ep.type_name is None:
            return None
        if ep.type_name not in type_names:
            error(p.name, ep.key, f"{role} '{ep.name}': type '{ep.type_name}' is not a message "
                  f"type; known: {', '.join(sorted(type_names))}")
            return None
        return ep.type_name

    # Outputs first: inputs are checked against them.
    producers: dict[str, list[tuple[Process, str]]] = {}
    for p in flow.processes:
        for ep in p.outputs:
            if ep.is_selector:
                error(p.name, ep.key, f"'{ep.name}': selectors are for inputs only; an output "
                      "names the topic it publishes")
                continue
            topic = registry.get(ep.name)
            if topic is None:
                error(p.name, ep.key, f"unknown topic '{ep.name}'; known topics: {known}")
                continue
            stated = declared_type(p, ep, topic, "output")
            if stated is not None and stated != _type_label(topic):
                error(p.name, ep.key, f"output '{ep.name}' is declared as {stated}, but the "
                      f"registry carries {_type_label(topic)} on it")
            producers.setdefault(ep.name, []).append((p, stated or _type_label(topic)))

    consumers: dict[str, list[str]] = {}
    for p in flow.processes:
        for ep in p.inputs:
            if ep.is_selector:
                select = SELECTORS.get(ep.name)
                if select is None:
                    error(p.name, ep.key, f"unknown selector '{ep.name}'; selectors: "
                          f"{', '.join(SELECTORS)}")
                elif ep.type_name is not None:
                    error(p.name, ep.key, f"'{ep.name}' selects topics of several types: it "
                          "takes no type")
                else:
                    for name in select():
                        consumers.setdefault(name, []).append(p.name)
                continue
            topic = registry.get(ep.name)
            if topic is None:
                error(p.name, ep.key, f"unknown topic '{ep.name}'; known topics: {known}")
                continue
            consumers.setdefault(ep.name, []).append(p.name)
            made_by = producers.get(ep.name, [])
            if not made_by and ep.name not in external:
                error(p.name, ep.key, f"input '{ep.name}' has no producer: no process lists it "
                      "in outputs and it is not in external_inputs")
            stated = declared_type(p, ep, topic, "input")
            if stated is None:
                continue
            if made_by:
                for producer, produced in made_by:
                    if produced != stated:
                        error(p.name, ep.key, f"input '{ep.name}' expects {stated}, but "
                              f"'{producer.name}' produces {produced} on it (the registry's "
                              f"type: {_type_label(topic)})")
            elif stated != _type_label(topic):
                error(p.name, ep.key, f"input '{ep.name}' expects {stated}, but the registry "
                      f"carries {_type_label(topic)} on it")

    if modules:
        problems += check_modules(flow)

    for p in flow.processes:
        for ep in p.outputs:
            if ep.name in registry and ep.name not in consumers:
                warning(p.name, ep.key, f"output '{ep.name}' has no consumer in this dataflow")
    for i, name in enumerate(flow.external_inputs):
        if name in registry and name not in consumers:
            warning(None, f"external_inputs[{i}]", f"external input '{name}' is consumed by no "
                    "process")
    return sorted(problems, key=lambda pr: pr.severity != "error")


_FIND_SPEC = """\
import importlib.util, sys
try:
    found = importlib.util.find_spec(sys.argv[1]) is not None
except Exception as err:
    print(f"{type(err).__name__}: {err}")
    found = False
sys.exit(0 if found else 3)
"""


def check_modules(flow: Dataflow, *, timeout_s: float = 60.0) -> list[Problem]:
    """That the program of every process exists and, where run is `<python> -m X`, that X can
    be found by that interpreter in the process's working directory and environment: asked of a
    child interpreter, because the supervisor's own sys.path is not the child's."""
    problems = []
    for p in flow.processes:
        cmd = flow.command(p)
        program = shutil.which(cmd[0], path=flow.environment(p).get("PATH"))
        if program is None:
            problems.append(Problem("error", flow.file, p.name, "run",
                                    f"program '{cmd[0]}' not found"))
            continue
        run = cmd[:len(p.run)]
        if "-m" not in run[1:-1] or not Path(program).name.startswith("python"):
            continue
        module = run[run.index("-m", 1) + 1]
        try:
            res = subprocess.run([program, "-c", _FIND_SPEC, module], cwd=flow.workdir,
                                 env=flow.environment(p), capture_output=True, text=True,
                                 timeout=timeout_s, stdin=subprocess.DEVNULL)
        except (OSError, subprocess.TimeoutExpired) as err:
            problems.append(Problem("error", flow.file, p.name, "run",
                                    f"could not check module '{module}': {err}"))
            continue
        if res.returncode != 0:
            lines = (res.stdout.strip() or res.stderr.strip()).splitlines()
            why = f" ({lines[-1]})" if lines else ""
            problems.append(Problem("error", flow.file, p.name, "run",
                                    f"module '{module}' not found by {program} in "
                                    f"{flow.workdir}{why}"))
    return problems


def check(path: Path | str, *, modules: bool = False) -> list[Problem]:
    """load and validate in one: every problem of the file, none raised."""
    try:
        flow = load(path)
    except DataflowError as err:
        return err.problems
    return validate(flow, modules=modules)
