"""The README's job-array recipe on a real single-node Slurm (issue 19, goal 5).

The test installs Debian's ``slurm-wlm`` and ``munge`` when they are missing (``apt-get``, as the
launcher's ``system_packages`` does; skipped, with the reason, only when that is impossible),
starts ``munged``, ``slurmctld`` and ``slurmd`` on this machine from a ``slurm.conf`` for localhost
with 2 CPUs in a temporary folder (its own sockets, ports, state and logs: nothing of the system's
Slurm or munge is used or changed), submits three subjects as ``sbatch --array=1-3``, and checks
that each task wrote its own folder and that ``./sinew cohort-report`` gathers them. The daemons
are stopped at the end.
"""

import csv
import json
import os
import shutil
import socket
import subprocess
import tempfile
import time
from pathlib import Path

import pytest

from conftest import REPO, SCENES

LOWER_LEG = SCENES / "vhf_lower_leg_l.json"
PACKAGES = ("slurm-wlm", "munge")
DAEMONS = ("munged", "slurmctld", "slurmd", "sbatch", "squeue", "scontrol", "mungekey")
#: coarse parameters so that each subject takes seconds: fewer smoothing iterations, bigger tets
COARSE = """[smooth]
smooth_iterations = 100
[tetmesh]
muscle_cell_size = 8.0
muscle_facet_size = 8.0
"""


def _installed():
    return all(shutil.which(name) or Path("/usr/sbin", name).exists() for name in DAEMONS)


def _install_or_skip():
    if _installed():
        return
    if not shutil.which("apt-get"):
        pytest.skip("slurm-wlm and munge are not installed and there is no apt-get to install them")
    sudo = [] if os.geteuid() == 0 else ["sudo", "-n"]
    if sudo and not shutil.which("sudo"):
        pytest.skip("slurm-wlm and munge are not installed and installing them needs root (no sudo)")
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    subprocess.run([*sudo, "apt-get", "update", "-qq"], env=env, capture_output=True)
    done = subprocess.run(
        [*sudo, "apt-get", "install", "-y", "-qq", *PACKAGES], env=env, capture_output=True, text=True
    )
    if done.returncode != 0 or not _installed():
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        pytest.skip(f"slurm-wlm and munge could not be installed with apt-get: {last}")


def _tool(name):
    return shutil.which(name) or str(Path("/usr/sbin", name))


def _free_ports(count):
    sockets = [socket.socket() for _ in range(count)]
    for s in sockets:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in sockets]
    for s in sockets:
        s.close()
    return ports


def _slurm_conf(folder, node, ports):
    return "\n".join(
        [
            "ClusterName=sinewtest",
            f"SlurmctldHost={node}(127.0.0.1)",
            f"SlurmctldPort={ports[0]}",
            f"SlurmdPort={ports[1]}",
            "SlurmUser=root",
            "SlurmdUser=root",
            "AuthType=auth/munge",
            "CredType=cred/munge",
            f"AuthInfo=socket={folder}/munge/munge.socket",
            f"StateSaveLocation={folder}/state",
            f"SlurmdSpoolDir={folder}/spool",
            f"SlurmctldPidFile={folder}/slurmctld.pid",
            f"SlurmdPidFile={folder}/slurmd.pid",
            f"SlurmctldLogFile={folder}/slurmctld.log",
            f"SlurmdLogFile={folder}/slurmd.log",
            "ProctrackType=proctrack/linuxproc",
            "TaskPlugin=task/none",
            "SchedulerType=sched/backfill",
            "SelectType=select/cons_tres",
            "SelectTypeParameters=CR_CPU",
            "ReturnToService=2",
            "MpiDefault=none",
            "JobAcctGatherType=jobacct_gather/none",
            "AccountingStorageType=accounting_storage/none",
            "JobCompType=jobcomp/none",
            f"NodeName={node} NodeAddr=127.0.0.1 CPUs=2 State=UNKNOWN",
            f"PartitionName=local Nodes={node} Default=YES MaxTime=INFINITE State=UP",
            "",
        ]
    )


def _pid(path):
    try:
        return int(Path(path).read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def _alive(pid):
    try:
        os.kill(pid, 0)
    except OSError:
        return False
    return True


@pytest.fixture
def slurm():
    """A running single-node Slurm: ``(folder, environment for its clients)``; stopped afterwards."""
    if os.geteuid() != 0:
        pytest.skip("the test starts slurmd, which runs jobs as their user, as root")
    _install_or_skip()
    folder = Path(tempfile.mkdtemp(prefix="sinew-slurm-"))  # short: a unix socket path has ~100 characters
    (folder / "munge").mkdir(mode=0o700)
    for sub in ("state", "spool"):
        (folder / sub).mkdir()
    node = socket.gethostname().split(".")[0]
    conf = folder / "slurm.conf"
    conf.write_text(_slurm_conf(folder, node, _free_ports(2)))
    env = dict(os.environ, SLURM_CONF=str(conf))
    munge = folder / "munge"
    started = []
    try:
        subprocess.run([_tool("mungekey"), "-c", "-k", str(munge / "munge.key")], check=True, capture_output=True)
        subprocess.run(
            [
                _tool("munged"),
                "-f",
                f"--socket={munge}/munge.socket",
                f"--key-file={munge}/munge.key",
                f"--log-file={munge}/munged.log",
                f"--pid-file={munge}/munged.pid",
                f"--seed-file={munge}/munged.seed",
            ],
            check=True,
            capture_output=True,
        )
        started.append(munge / "munged.pid")
        subprocess.run([_tool("slurmctld"), "-f", str(conf)], check=True, capture_output=True, env=env)
        started.append(folder / "slurmctld.pid")
        subprocess.run([_tool("slurmd"), "-f", str(conf), "-N", node], check=True, capture_output=True, env=env)
        started.append(folder / "slurmd.pid")
        deadline = time.monotonic() + 60
        while True:  # the node registers with the controller
            state = subprocess.run(["sinfo", "-h", "-N", "-o", "%T"], capture_output=True, text=True, env=env)
            if state.stdout.strip() == "idle":
                break
            assert time.monotonic() < deadline, (
                f"the Slurm node did not come up: {state.stdout} {state.stderr}"
                f"{(folder / 'slurmctld.log').read_text()[-2000:]}"
            )
            time.sleep(0.5)
        yield folder, env
    finally:
        subprocess.run([_tool("scontrol"), "shutdown"], capture_output=True, env=env)
        subprocess.run([_tool("munged"), "-s", f"--socket={munge}/munge.socket"], capture_output=True)
        deadline = time.monotonic() + 20
        pids = [p for p in (_pid(path) for path in started) if p]
        while any(_alive(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.2)
        for pid in pids:  # only the daemons this test started, by their pid files
            if _alive(pid):
                os.kill(pid, 9)
        shutil.rmtree(folder, ignore_errors=True)


def test_job_array_on_slurm_writes_each_subject_and_the_cohort_report(slurm, tmp_path):
    folder, env = slurm
    # the phantom and two small subjects cut from the real lower leg: a muscle and the bone it
    # attaches to (the FE model needs a held part); small_b also names a surface that is missing
    scene = json.loads(LOWER_LEG.read_text())
    entries = {o["name"]: dict(o, surface=str((LOWER_LEG.parent / o["surface"]).resolve())) for o in scene["objects"]}
    sources = ["phantom"]
    for name, objects in (
        ("small_a", [entries["popliteus_l"], entries["tibia_l"]]),
        (
            "small_b",
            [
                entries["tibialis_anterior_l"],
                entries["tibia_l"],
                {"name": "ghost", "role": "muscle", "surface": "missing.ply"},
            ],
        ),
    ):
        path = tmp_path / f"{name}.json"
        path.write_text(
            json.dumps({"format": "sinew-dataset/1", "name": name, "units": "mm", "superior": "+z", "objects": objects})
        )
        sources.append(str(path))
    (tmp_path / "manifests.txt").write_text("\n".join(sources) + "\n")
    (tmp_path / "coarse.toml").write_text(COARSE)
    cohort = tmp_path / "cohort"
    # the README's recipe (one CPU per task here, so that both of the node's CPUs are used)
    script = tmp_path / "cohort.sh"
    script.write_text(
        "#!/bin/bash\n#SBATCH --array=1-3 --cpus-per-task=1\n"
        f'"{REPO}/sinew" run $(cat manifests.txt) --out cohort/ --task-index "$SLURM_ARRAY_TASK_ID" '
        "--workers 1 --params coarse.toml\n"
    )
    submitted = subprocess.run(
        ["sbatch", "--parsable", f"--chdir={tmp_path}", f"--output={tmp_path}/slurm-%A_%a.out", str(script)],
        capture_output=True,
        text=True,
        env=env,
    )
    assert submitted.returncode == 0, submitted.stderr
    job = submitted.stdout.strip().split(";")[0]
    deadline = time.monotonic() + 1200
    while subprocess.run(["squeue", "-h", "-j", job], capture_output=True, text=True, env=env).stdout.strip():
        assert time.monotonic() < deadline, "the job array did not finish in 20 minutes"
        time.sleep(2)
    shown = subprocess.run(["scontrol", "-o", "show", "job", job], capture_output=True, text=True, env=env).stdout
    states = {
        int(field.split("=")[1]): line
        for line in shown.splitlines()
        for field in line.split()
        if field.startswith("ArrayTaskId=")
    }
    assert sorted(states) == [1, 2, 3], shown
    logs = {k: (tmp_path / f"slurm-{job}_{k}.out").read_text() for k in (1, 2, 3)}
    # exit codes: 0 for both clean subjects, 1 for small_b (its 'ghost' has no surface file)
    for k, expected in ((1, "COMPLETED"), (2, "COMPLETED"), (3, "FAILED")):
        assert f"JobState={expected}" in states[k], (states[k], logs[k])
    assert sorted(p.name for p in cohort.iterdir()) == ["phantom", "small_a", "small_b"]
    for name in ("phantom", "small_a", "small_b"):
        report = json.loads((cohort / name / "report.json").read_text())
        assert report["dataset"] == name or name == "phantom"
        assert report["stages_run"][-1] == "export"
        assert any((cohort / name).glob("*.inp")), sorted(p.name for p in (cohort / name).iterdir())
    report_b = json.loads((cohort / "small_b" / "report.json").read_text())
    assert report_b["objects"]["ghost"]["status"] == "failed"
    assert report_b["objects"]["tibialis_anterior_l"]["status"] == "ok"

    done = subprocess.run([str(REPO / "sinew"), "cohort-report", str(cohort)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "3 subjects, 1 with failures: small_b" in done.stdout
    with open(cohort / "cohort.csv", newline="") as fh:
        rows = {r["subject"]: r for r in csv.DictReader(fh)}
    assert sorted(rows) == ["phantom", "small_a", "small_b"]
    for name, row in rows.items():
        report = json.loads((cohort / name / "report.json").read_text())
        assert float(row["total_s"]) == pytest.approx(report["timings_s"]["total"])
        assert int(row["tets"]) == sum(o["tets"]["elements"] for o in report["objects"].values() if o.get("tets"))
        assert int(row["tets"]) > 1000
    assert (rows["small_b"]["failed"], rows["small_b"]["status"]) == ("1", "failed")
    assert (rows["phantom"]["failed"], rows["small_a"]["failed"]) == ("0", "0")
    from PIL import Image  # matplotlib's own image library: the plot is a PNG it reads

    with Image.open(cohort / "cohort.png") as image:
        assert image.format == "PNG" and image.size[0] > 300
