"""Report directory names and the facts a report's provenance is built from."""

from pipeline import provenance as pv


def test_only_result_changing_overrides_name_a_new_report_directory():
    execution = ["runtime.workers=2", "tracking=none", "tracking.uri=sqlite:///x.db", "hydra/launcher=local",
                 "hydra.launcher.n_jobs=2", "paths.data=/d", "force=true", "verbose=true", "target=report",
                 "experiment=smoke", "sweep.x=a"]
    assert pv.report_name("smoke", execution) == "smoke"
    a = pv.report_name("smoke", ["relay_explorer.k_r=0.5", "seed=1", *execution])
    assert a == pv.report_name("smoke", ["seed=1", "relay_explorer.k_r=0.5"])  # order does not matter
    assert a.startswith("smoke+") and len(a) == len("smoke+") + pv.OVERRIDE_HASH_LENGTH
    assert a != pv.report_name("smoke", ["relay_explorer.k_r=0.6", "seed=1"])
    assert pv.result_overrides(["+extra.key=1", "~report.paper", "runtime.threads=4"]) == [
        "+extra.key=1", "~report.paper"]


def test_git_state_versions_and_machine(tmp_path):
    git = pv.git_state()
    assert len(git["commit"]) == 40 and isinstance(git["dirty"], bool)
    assert pv.git_state(tmp_path) == {"commit": None, "dirty": None}  # not a checkout
    versions = pv.versions()
    assert {"python", "numpy", "hydra-core"} <= set(versions)
    assert pv.machine()["cpus"] >= 1


def test_dirty_means_a_tracked_file_differs_from_the_commit(tmp_path):
    import subprocess

    def git(*args):
        subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=tmp_path, check=True,
                       capture_output=True)

    git("init", "-q")
    assert pv.git_state(tmp_path) == {"commit": None, "dirty": None}  # no commit yet
    (tmp_path / "a.txt").write_text("1")
    git("add", "a.txt")
    git("commit", "-q", "-m", "a")
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=tmp_path, capture_output=True, text=True).stdout
    (tmp_path / "new.txt").write_text("untracked")
    assert pv.git_state.__wrapped__(tmp_path) == {"commit": head.strip(), "dirty": False}
    (tmp_path / "a.txt").write_text("2")
    assert pv.git_state.__wrapped__(tmp_path) == {"commit": head.strip(), "dirty": True}


def test_versions_from_the_metadata_header_are_the_distributions_own():
    from importlib import metadata

    dists = list(metadata.distributions())
    assert len(dists) > 10 and all(pv._version(d) == d.version for d in dists)


def test_versions_from_the_metadata_directory_names_are_the_distributions_own():
    from importlib import metadata

    listed = pv.listed_versions()
    dists = {pv._normalised(d.name): d.version for d in metadata.distributions()}
    assert {"numpy", "hydra_core", "omegaconf"} <= set(listed)
    assert all(dists[name] == version for name, version in listed.items())
    found = pv.versions.__wrapped__()
    assert all(version == metadata.version(dist) for dist, version in found.items() if dist != "python")
