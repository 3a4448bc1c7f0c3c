"""The comparison suite's plan file (benchmarks/compare/plans/*.toml) and what follows from
it: the runs (task × agent × seed), their ids, folders, launcher command lines, budgets and
completion markers. Read by runner.py (which launches the runs) and compare.py (which
summarises them), so that both agree on every name and path.

Plan format (TOML):

    [plan]
    name = "merl-vs-baselines"  # optional: default the file's name; names runs/compare-<name>/
    frames = 100000             # budget per run in env frames = agent steps × action repeat
    seeds = [1, 2, 3, 4, 5]
    parallel = 1                # runs at a time, 1 or 2 (COMPARE_PARALLEL overrides)
    max_seconds = 86400         # wall-time cap per run (the launcher's run.max_seconds); a
                                # run stopped by it has not finished and runs again next time
    candidate = "merl"          # the agent whose probability of improvement over each
                                # other agent is reported
    set = ["key=value", ...]    # optional: overrides for every run

    [[task]]
    name = "dmc/cartpole-swingup"
    max_return = 1000           # optional: the score normaliser (default 1000 for dmc/*)
    success = false             # optional: the task reports a success rate (default: jaco/*)
    [task.set]                  # optional: overrides for one agent on this task only
    drqv2 = ["learner.agent.ddpg.std_schedule.duration=100000"]

    [[agent]]
    name = "merl"               # [a-z0-9-]: names the runs
    label = "MERL"              # optional: in tables and figures
    config = "deploy/configs/merl-cartpole-cpu.toml"
    action_repeat = 8           # optional: set on the run; default the config's (else 1)
    set = ["key=value", ...]    # optional: the agent's own overrides

The budget goes to the launcher as run.max_env_steps = ceil(frames / action repeat) (the
launcher counts agent steps, the replay server's inserts, summed over actors). A run has
finished when the launcher exits 0 having reached that many agent steps with at least one
evaluation of trained weights; then runner.py writes the marker `done.json` in its folder,
and only then is it skipped and summarised.
"""
from __future__ import annotations

import hashlib
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MARKER = "done.json"
# What the archive keeps of a finished run: everything the summary reads (the last rows of
# metrics.csv and progress.csv stand for the whole files), a few kB a run.
ARCHIVED = ("config.toml", "eval.csv", "summary.txt", MARKER)
TAILED = ("metrics.csv", "progress.csv")
# The seed keys of every process (as benchmarks/learning/run.sh sets them).
SEED_KEYS = ("actor.seed", "learner.run.seed", "replay.seed")
NAME = re.compile(r"^[a-z0-9][a-z0-9-]*$")
# Overrides that change where and how safely a run goes, not what it learns: a run that
# differs from the plan only in these is the same run.
NOT_IDENTITY = ("run.dir=", "run.max_seconds=", "replay.checkpoint.period_s=", "learner.run.checkpoint_every=")


@dataclass(frozen=True)
class Task:
    name: str
    max_return: float
    success: bool
    sets: tuple[tuple[str, tuple[str, ...]], ...] = ()  # (agent name, overrides)

    @property
    def slug(self) -> str:
        """The task as a file name: dmc/cartpole-swingup -> dmc-cartpole-swingup."""
        return self.name.replace("/", "-")


@dataclass(frozen=True)
class Agent:
    name: str
    label: str
    config: str
    action_repeat: int
    sets: tuple[str, ...]
    repeat_from_plan: bool


@dataclass(frozen=True)
class RunSpec:
    plan: "Plan"
    task: Task
    agent: Agent
    seed: int

    @property
    def id(self) -> str:
        """The launcher's run.id (namespaces the shared memory; at most 64 characters)."""
        tail = f"{self.agent.name}-{self.task.slug}-s{self.seed}"
        full = f"{self.plan.name}-{tail}"
        if len(full) <= 64:
            return full
        short = f"{hashlib.sha1(self.plan.name.encode()).hexdigest()[:6]}-{tail}"
        if len(short) > 64:
            raise ValueError(f"run id {short!r} is longer than 64 characters: shorten the agent or task name")
        return short

    @property
    def dir(self) -> Path:
        return self.plan.runs_dir / self.id

    @property
    def agent_steps(self) -> int:
        return math.ceil(self.plan.frames / self.agent.action_repeat)

    def overrides(self) -> list[str]:
        """The launcher's --set list for this run, in order (later wins)."""
        sets = [f"env.task={toml_str(self.task.name)}"]
        if self.agent.repeat_from_plan:
            sets.append(f"env.wrappers.action_repeat={self.agent.action_repeat}")
        sets += list(self.plan.sets) + list(self.agent.sets) + list(dict(self.task.sets).get(self.agent.name, ()))
        sets += [f"{key}={self.seed}" for key in SEED_KEYS]
        sets += [f"run.max_env_steps={self.agent_steps}", f"run.max_seconds={self.plan.max_seconds}",
                 f"run.id={toml_str(self.id)}", f"run.dir={toml_str(str(self.plan.runs_dir))}"]
        return sets

    def command(self, launcher: Path) -> list[str]:
        cmd = [str(launcher), str(ROOT / self.agent.config)]
        for kv in self.overrides():
            cmd += ["--set", kv]
        return cmd

    def identity(self) -> dict:
        """What makes two runs the same run (kept in the marker; checked on resume)."""
        return {"task": self.task.name, "agent": self.agent.name, "seed": self.seed, "config": self.agent.config,
                "action_repeat": self.agent.action_repeat, "frames": self.plan.frames,
                "agent_steps": self.agent_steps,
                "overrides": [kv for kv in self.overrides() if not kv.startswith(NOT_IDENTITY)]}

    @property
    def archived(self) -> Path:
        """Where the run's compact results are kept for good (`Plan.archive`)."""
        return self.plan.archive / self.id

    def done(self) -> bool:
        return (self.dir / MARKER).is_file() or (self.archived / MARKER).is_file()

    def results(self) -> Path:
        """The folder to read a finished run from: its run directory, or its archive."""
        return self.dir if (self.dir / MARKER).is_file() else self.archived


@dataclass(frozen=True)
class Plan:
    path: Path
    name: str
    frames: int
    seeds: tuple[int, ...]
    parallel: int
    max_seconds: float
    candidate: str
    sets: tuple[str, ...]
    tasks: tuple[Task, ...]
    agents: tuple[Agent, ...]
    out: Path = field(default=Path())
    archive: Path = field(default=Path())

    @property
    def runs_dir(self) -> Path:
        return self.out / "runs"

    def runs(self) -> list[RunSpec]:
        """Every run, seed by seed (so a stopped suite holds whole seeds of every agent)."""
        return [RunSpec(self, task, agent, seed) for seed in self.seeds for task in self.tasks for agent in self.agents]

    def agent(self, name: str) -> Agent:
        return next(a for a in self.agents if a.name == name)


def toml_str(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def config_repeat(config: Path) -> int:
    """The action repeat a config file sets (env.wrappers.action_repeat), 1 if none."""
    table = tomllib.loads(config.read_text())
    return int(table.get("env", {}).get("wrappers", {}).get("action_repeat", 1))


def load(path: str | Path, out: str | Path | None = None) -> Plan:
    """Reads and checks a plan; `out` defaults to runs/compare-<name>/ under the repository.
    The archive of finished runs' compact results (`ARCHIVED` files: what the summary
    reads) is benchmarks/compare/results/<name>/, tracked in git so that a suite spread
    over many sessions or machines keeps every finished run; with `out` given (tests,
    experiments) it is <out>/archive."""
    path = Path(path)
    data = tomllib.loads(path.read_text())
    bad = set(data) - {"plan", "task", "agent"}
    if bad:
        raise ValueError(f"{path}: unknown table(s) {sorted(bad)} (expected [plan], [[task]], [[agent]])")
    head = data.get("plan", {})
    known = {"name", "frames", "seeds", "parallel", "max_seconds", "candidate", "set"}
    if set(head) - known:
        raise ValueError(f"{path}: unknown [plan] key(s) {sorted(set(head) - known)}")
    name = head.get("name", path.stem)
    if not NAME.match(name):
        raise ValueError(f"{path}: plan name {name!r} must be lower-case letters, digits and '-'")
    tasks = []
    for t in data.get("task", []):
        if set(t) - {"name", "max_return", "success", "set"}:
            raise ValueError(f"{path}: unknown [[task]] key(s) {sorted(set(t) - {'name', 'max_return', 'success', 'set'})}")
        task_name = t["name"]
        if "max_return" not in t and not task_name.startswith("dmc/"):
            raise ValueError(f"{path}: task {task_name} needs max_return (the score normaliser)")
        sets = tuple((agent, tuple(kvs)) for agent, kvs in t.get("set", {}).items())
        tasks.append(Task(task_name, float(t.get("max_return", 1000.0)), bool(t.get("success", task_name.startswith("jaco/"))), sets))
    agents = []
    for a in data.get("agent", []):
        if set(a) - {"name", "label", "config", "action_repeat", "set"}:
            raise ValueError(f"{path}: unknown [[agent]] key(s) {sorted(set(a) - {'name', 'label', 'config', 'action_repeat', 'set'})}")
        if not NAME.match(a["name"]):
            raise ValueError(f"{path}: agent name {a['name']!r} must be lower-case letters, digits and '-'")
        config = ROOT / a["config"]
        if not config.is_file():
            raise ValueError(f"{path}: agent {a['name']}: no config {a['config']}")
        repeat = int(a["action_repeat"]) if "action_repeat" in a else config_repeat(config)
        agents.append(Agent(a["name"], a.get("label", a["name"]), a["config"], repeat, tuple(a.get("set", [])), "action_repeat" in a))
    if not tasks or not agents:
        raise ValueError(f"{path}: a plan needs at least one [[task]] and one [[agent]]")
    for task in tasks:
        for agent, _ in task.sets:
            if agent not in {a.name for a in agents}:
                raise ValueError(f"{path}: task {task.name}: [task.set] names {agent!r}, not an agent of the plan")
    for what, names in (("task", [t.name for t in tasks]), ("agent", [a.name for a in agents])):
        if len(set(names)) != len(names):
            raise ValueError(f"{path}: a {what} is listed twice")
    candidate = head.get("candidate", agents[0].name)
    if candidate not in {a.name for a in agents}:
        raise ValueError(f"{path}: candidate {candidate!r} is not an agent of the plan")
    parallel = int(head.get("parallel", 1))
    if parallel not in (1, 2):
        raise ValueError(f"{path}: parallel must be 1 or 2")
    seeds = tuple(int(s) for s in head.get("seeds", [1, 2, 3, 4, 5]))
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"{path}: a seed is listed twice")
    out_dir = Path(out) if out else ROOT / "runs" / f"compare-{name}"
    archive = out_dir / "archive" if out else ROOT / "benchmarks" / "compare" / "results" / name
    plan = Plan(path=path, name=name, frames=int(head["frames"]), seeds=seeds, parallel=parallel,
                max_seconds=float(head.get("max_seconds", 86400)), candidate=candidate,
                sets=tuple(head.get("set", [])), tasks=tuple(tasks), agents=tuple(agents), out=out_dir.resolve(),
                archive=archive.resolve())
    for run in plan.runs():
        run.id  # noqa: B018 — raises if an id is too long
    return plan
