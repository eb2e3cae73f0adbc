"""Generated bad input to the newest entry points: each is refused with one clean line, before any work.

``xrl envs``, ``--env-module``/``XRL_ENV_MODULES``, ids the installed Gymnasium may or may not know,
RL Zoo folders for ``--agent``, ``--backend``/``--ray-address``, ``rank --stream --chunk-episodes``,
``export-minari``/``import-minari`` and the dashboard's zipped uploads. Every case runs in process
through ``xrl_core.cli.main.main`` and must give a non-zero exit, exactly one ``error:`` line on
stderr, no traceback, nothing at the output target (no file, folder or temp file), no code run from
a hostile file, and no Ray cluster started. The regression tests at the end pin the bugs this fuzzing
found (each names the input that showed it).
"""

from __future__ import annotations

import contextlib
import io
import os
import pickle
import shutil
import stat
import sys
import zipfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from xrl_core.data.assets import bundled
from xrl_core.cli.main import main
from xrl_core.foundations.errors import InvalidParameterError, XRLError

LL = "LunarLander-v3"
FUZZ = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
EVIL_PICKLE = b"\x80\x04cos\nsystem\n(S'touch {marker}'\ntR."


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Hostile modules, RL Zoo folders, Minari folders and output places, made once."""
    root = tmp_path_factory.mktemp("fuzz_new")
    f = {"root": root, "marker": root / "pwned", "out": root / "out"}
    evil = EVIL_PICKLE.replace(b"{marker}", str(f["marker"]).encode())
    mods = root / "mods"
    mods.mkdir()
    (mods / "xrlfz_raises.py").write_text('raise RuntimeError("boom\\nsecond line")\n')
    (mods / "xrlfz_exits.py").write_text('import sys\nsys.exit("bye")\n')
    (mods / "xrlfz_syntax.py").write_text("def (\n")
    (mods / "xrlfz_pwns.py").write_text(f"open({str(f['marker'])!r}, 'w').write('x')\nraise ValueError('after')\n")
    f["mods"] = mods

    agent = bundled(LL).agent
    zoo = root / "zoo"

    def folder(name, model=True, **params):
        d = zoo / "ppo" / name
        (d / LL).mkdir(parents=True)
        if model is True:
            shutil.copy(agent, d / f"{LL}.zip")
        elif model is not None:
            (d / f"{LL}.zip").write_bytes(model)
        for fname, data in params.items():
            p = d / LL / fname.replace("_", ".", 1)
            p.write_bytes(data if isinstance(data, bytes) else data.encode())
        return d

    f["agent_dirs"] = {
        "empty": folder("empty", model=None),
        "junk": folder("junk", model=None, config_yml=":\n- [unclosed"),
        "fake-zip": folder("fakezip", model=b"PK\x03\x04" + b"\0" * 60),
        "text-zip": folder("textzip", model=b"not a zip at all"),
        "evil-vecnormalize": folder(f"{LL}_1", vecnormalize_pkl=evil),
        "garbage-vecnormalize": folder(f"{LL}_2", vecnormalize_pkl=b"garbage"),
        "empty-vecnormalize": folder(f"{LL}_3", vecnormalize_pkl=b""),
        "dict-vecnormalize": folder(f"{LL}_4", vecnormalize_pkl=pickle.dumps({"a": 1})),
        "normalize-without-pkl": folder(f"{LL}_5", config_yml="normalize: true\n"),
        "config-a-list": folder(f"{LL}_6", config_yml="- a\n- b\n"),
        "config-binary": folder(f"{LL}_7", config_yml=b"\x00\xff\xfe"),
        "config-python-tag": folder(f"{LL}_8", config_yml="!!python/object/apply:os.system ['touch /tmp/x']\n"),
        "normalize-code": folder(f"{LL}_9", vecnormalize_pkl=b"x",
                                 config_yml="normalize: \"dict(a=__import__('os').system('id'))\"\n"),
        "env-wrapper": folder(f"{LL}_10", config_yml="env_wrapper: gymnasium.wrappers.TimeLimit\n"),
        "frame-stack": folder(f"{LL}_11", config_yml="frame_stack: 4\n"),
        "other-env": folder(f"{LL}_12", config_yml="{}\n", args_yml="env: Acrobot-v1\n"),
        "args-env-a-list": folder(f"{LL}_13", config_yml="{}\n", args_yml="env: [1, 2]\n"),
        "args-env-empty": folder(f"{LL}_14", config_yml="{}\n", args_yml="env: ''\n"),
        "deep-yaml": folder(f"{LL}_15", config_yml="x: " + "[" * 5000 + "\n"),
    }
    two = zoo / "two_zips"
    two.mkdir()
    shutil.copy(agent, two / "a.zip")
    shutil.copy(agent, two / "b.zip")
    f["agent_dirs"]["two-zips"] = two
    loops = root / "loops"
    loops.mkdir()
    (loops / "a").symlink_to(loops / "b")
    (loops / "b").symlink_to(loops / "a")
    (loops / "self").symlink_to(loops / "self")
    (loops / "sub").symlink_to(loops)
    (loops / f"{LL}.zip").symlink_to(loops / f"{LL}.zip")
    f["agent_dirs"].update({"symlink-loop": loops / "a", "self-link": loops / "self", "dir-of-loops": loops})

    (root / "a_file").write_text("x")
    f["a_file"] = root / "a_file"
    keep = root / "nonempty"
    keep.mkdir()
    (keep / "keep.txt").write_text("keep")
    f["nonempty"] = keep
    f["dataset"] = bundled(LL).dataset("frozen")
    mi = root / "minari"
    for name, meta in [("no-metadata", None), ("bad-json", "{not json"), ("a-list", "[1, 2]"),
                       ("no-version", '{"dataset_id": "x/y-v0"}'), ("binary", b"\xff\xfe\x00")]:
        d = mi / name / "data"
        d.mkdir(parents=True)
        if meta is not None:
            (d / "metadata.json").write_bytes(meta if isinstance(meta, bytes) else meta.encode())
    f["minari"] = mi
    sys.path.insert(0, str(mods))
    yield f
    sys.path.remove(str(mods))


def refused(argv, target=None, marker=None) -> str:
    """Run ``xrl argv`` in process; assert it is refused with one line and leaves nothing; return the line."""
    saved = os.environ.get("XRL_ENV_MODULES")
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            code = main([str(a) for a in argv])
    finally:
        if saved is None:
            os.environ.pop("XRL_ENV_MODULES", None)
        else:
            os.environ["XRL_ENV_MODULES"] = saved
    text = err.getvalue()
    lines = text.strip().splitlines()
    assert code not in (0, None), f"accepted: {argv}"
    assert "Traceback" not in text, text
    assert len(lines) == 1 and lines[0].startswith("error: "), f"{argv}: {text!r}"
    if marker is not None:
        assert not Path(marker).exists(), "code from a hostile file ran"
    if target is not None:
        target = Path(target)
        assert not target.exists(), f"{target} was written"
        if target.parent.exists():
            assert not list(target.parent.glob(f".{target.stem}*.tmp*")), "a temp file was left behind"
            assert not list(target.parent.glob(".xrl*")), "a temp folder was left behind"
    ray = sys.modules.get("ray")
    assert ray is None or not ray.is_initialized(), "a Ray cluster was started"
    return lines[0]


# -- environment ids ---------------------------------------------------------------------------------------
def _unknown(env_id: str) -> bool:
    import gymnasium as gym

    from xrl_core.envs.spec import ENVS

    return env_id not in ENVS and env_id not in gym.registry and not env_id.startswith("-")


ENV_IDS = st.one_of(
    st.text(alphabet=st.sampled_from("ab-v0:/\\. üñï日本\x00\t"), min_size=0, max_size=30),
    st.text(min_size=1, max_size=20),
    st.builds(lambda a, b: f"{a}:{b}", st.text(max_size=10), st.sampled_from(["CartPole-v1", LL, "x"])),
    st.builds(lambda n: "x" * n + "-v0", st.integers(200, 5000)),
)


@FUZZ
@given(env_id=ENV_IDS)
def test_nonsense_env_ids_are_refused_by_every_entry_point(files, env_id):
    assume(_unknown(env_id))
    out = files["out"] / "c.parquet"
    refused(["envs", env_id])
    refused(["info", "--env", env_id])
    refused(["rank", "--env", env_id, "--dataset-kind", "frozen"])
    refused(["collect", "--env", env_id, "--episodes", "1", "--out", out], out)
    refused(["import-minari", str(files["minari"] / "no-version"), "--env", env_id, "--out", out], out)


def test_an_unknown_id_names_where_the_known_ones_are(files):
    line = refused(["envs", "Nope-v0"])
    assert "xrl envs --all" in line
    assert "--env-module" in refused(["envs", "my_pkg:Env-v0"])


# -- --env-module and XRL_ENV_MODULES ----------------------------------------------------------------------
ENV_MODULES = {
    "missing": ("xrlfz_no_such_module", "cannot be imported"),
    "dotted-missing": ("os.path.xrlfz_nope", "cannot be imported"),
    "raises": ("xrlfz_raises", "RuntimeError"),
    "calls-sys-exit": ("xrlfz_exits", "SystemExit"),
    "syntax-error": ("xrlfz_syntax", "SyntaxError"),
    "runs-then-raises": ("xrlfz_pwns", "ValueError"),
    "file-path": ("{mods}/xrlfz_raises.py", "--env-module xrlfz_raises"),
    "relative-path": ("./xrlfz_raises.py", "--env-module xrlfz_raises"),
    "relative-import": (".xrlfz_raises", "not a module name"),
    "double-dot": ("a..b", "not a module name"),
    "empty": ("", "empty"),
    "blank": ("   ", "empty"),
}


@pytest.mark.parametrize("case", list(ENV_MODULES), ids=list(ENV_MODULES))
@pytest.mark.parametrize("command", ["envs", "info", "rank", "collect", "import-minari", "export-minari"])
def test_a_bad_env_module_is_one_line_on_every_command(files, case, command):
    name, says = ENV_MODULES[case]
    name = name.replace("{mods}", str(files["mods"]))
    out = files["out"] / "c.parquet"
    argv = {"envs": ["envs"], "info": ["info", "--env", LL], "rank": ["rank", "--env", LL, "--dataset-kind", "frozen"],
            "collect": ["collect", "--env", LL, "--episodes", "1", "--out", out],
            "import-minari": ["import-minari", str(files["minari"] / "no-version"), "--out", out],
            "export-minari": ["export-minari", files["dataset"], "--out", files["out"] / "m"]}[command]
    line = refused([*argv, "--env-module", name], {"collect": out, "import-minari": out,
                                                  "export-minari": files["out"] / "m"}.get(command))
    assert says in line, line
    sys.modules.pop("xrlfz_pwns", None)
    files["marker"].unlink(missing_ok=True)  # xrlfz_pwns runs on purpose: naming a module is the opt-in


@pytest.mark.parametrize("case", ["missing", "raises", "calls-sys-exit", "file-path", "double-dot"])
def test_a_bad_xrl_env_modules_variable_is_one_line(files, case, monkeypatch):
    name, says = ENV_MODULES[case]
    monkeypatch.setenv("XRL_ENV_MODULES", f"json,{name.replace('{mods}', str(files['mods']))},")
    assert says in refused(["envs"])


@FUZZ
@given(name=st.text(min_size=1, max_size=40))
def test_any_env_module_name_is_imported_or_refused_in_one_line(files, name):
    assume(name.strip() and name.strip() not in sys.modules and "," not in name)
    refused(["envs", "--env-module", name])


# -- --agent DIR: RL Zoo folders ---------------------------------------------------------------------------
AGENT_DIRS = ["empty", "junk", "fake-zip", "text-zip", "evil-vecnormalize", "garbage-vecnormalize",
              "empty-vecnormalize", "dict-vecnormalize", "normalize-without-pkl", "config-a-list", "config-binary",
              "config-python-tag", "normalize-code", "env-wrapper", "frame-stack", "other-env", "args-env-a-list",
              "args-env-empty", "deep-yaml", "two-zips", "symlink-loop", "self-link", "dir-of-loops"]


@pytest.mark.parametrize("key", AGENT_DIRS)
@pytest.mark.parametrize("command", ["rank", "collect"])
def test_a_broken_or_hostile_zoo_folder_is_refused(files, key, command):
    out = files["out"] / "c.parquet"
    agent = files["agent_dirs"][key]
    argv = (["rank", "--env", LL, "--dataset-kind", "frozen"] if command == "rank"
            else ["collect", "--env", LL, "--episodes", "1", "--out", out])
    refused([*argv, "--agent", agent], out if command == "collect" else None, files["marker"])


@FUZZ
@given(tree=st.dictionaries(st.sampled_from([f"{LL}.zip", "best_model.zip", "rl_model_10_steps.zip", "x.zip",
                                             f"{LL}/config.yml", f"{LL}/vecnormalize.pkl", f"{LL}/args.yml"]),
                            st.binary(max_size=64), min_size=1))
def test_a_zoo_folder_of_random_bytes_is_refused(files, tree, tmp_path_factory):
    d = tmp_path_factory.mktemp("rand_zoo") / f"{LL}_1"
    for name, data in tree.items():
        (d / name).parent.mkdir(parents=True, exist_ok=True)
        (d / name).write_bytes(data)
    assume(any(n.endswith(".zip") for n in tree))
    out = files["out"] / "c.parquet"
    refused(["collect", "--env", LL, "--episodes", "1", "--agent", d, "--out", out], out, files["marker"])


# -- --backend / --ray-address: fail in seconds, never start Ray -------------------------------------------
RAY_ADDRESSES = ["", " ", "host", "host:", ":6379", "host:0", "host:65536", "host:-1", "host:99999999999999999999",
                 "::1", "[::1]", "fe80::1:6379", "a b:6379", "ray://1.2.3.4:10001", "http://127.0.0.1:6379",
                 "localhost:abc", "127.0.0.1:+80", "127.0.0.1:\u0661\u0662", "x" * 300 + ":6379", "a:b:c",
                 "127.0.0.1:1", "[::1]:1", "127.0.0.1:6379:6379"]


@pytest.mark.parametrize("address", RAY_ADDRESSES, ids=[repr(a)[:30] for a in RAY_ADDRESSES])
@pytest.mark.parametrize("command", ["rank", "explain"])
def test_a_malformed_or_dead_ray_address_is_refused_without_starting_ray(files, address, command):
    argv = ["rank", "--env", LL, "--dataset-kind", "frozen"] if command == "rank" else [
        "explain", "--env", LL, "--dataset-kind", "frozen", "--trajectory", "0", "--branch-steps", "0"]
    refused([*argv, "--backend", "ray", "--ray-address", address])


@FUZZ
@given(host=st.sampled_from(["127.0.0.1", "localhost", "[::1]", "h", ""]),
       port=st.one_of(st.integers(max_value=0), st.integers(min_value=65536), st.text(max_size=8)))
def test_a_generated_bad_port_is_refused_in_one_line(files, host, port):
    assume(not (isinstance(port, str) and port.isascii() and port.isdigit() and 0 < int(port) < 65536))
    refused(["rank", "--env", LL, "--dataset-kind", "frozen", "--backend", "ray", "--ray-address", f"{host}:{port}"])


@pytest.mark.parametrize("backend", ["bogus", "", "RAY", "Local", "dask"])
def test_an_unknown_backend_is_refused(files, backend):
    refused(["rank", "--env", LL, "--dataset-kind", "frozen", "--backend", backend])


def test_ray_options_that_do_not_fit_together_are_refused(files):
    base = ["rank", "--env", LL, "--dataset-kind", "frozen"]
    assert "needs --backend ray" in refused([*base, "--ray-address", "127.0.0.1:6379"])
    # streamed, the tabular estimator has nothing to run on a cluster (lookahead's branches do run there)
    assert "does not branch" in refused([*base, "--stream", "--backend", "ray"])


# -- rank --stream --chunk-episodes ------------------------------------------------------------------------
@FUZZ
@given(n=st.one_of(st.integers(max_value=0), st.integers(min_value=10_000_001), st.text(max_size=6)))
def test_a_bad_chunk_size_is_refused_before_any_scoring(files, n):
    if isinstance(n, str):
        with contextlib.suppress(ValueError):
            assume(not 1 <= int(n) <= 10_000_000)  # int() takes ' 7', '+7', '1_0' and other scripts' digits
    refused(["rank", "--env", LL, "--dataset", files["dataset"], "--stream", "--chunk-episodes", str(n)])


@pytest.mark.parametrize("n", ["0", "-1", "1.5", "abc", "", "1e3", "0x10", str(2**63), "99999999999999999999"])
def test_chunk_episodes_table(files, n):
    refused(["rank", "--env", LL, "--dataset", files["dataset"], "--stream", "--chunk-episodes", n])


def test_chunk_episodes_without_stream_is_refused(files):
    line = refused(["rank", "--env", LL, "--dataset-kind", "frozen", "--chunk-episodes", "8"])
    assert "--stream" in line


# -- export-minari / import-minari -------------------------------------------------------------------------
def test_export_minari_onto_a_taken_or_impossible_place_is_refused(files):
    ds = files["dataset"]
    before = sorted(p.name for p in files["nonempty"].iterdir())
    refused(["export-minari", ds, "--out", files["a_file"]])
    refused(["export-minari", ds, "--out", files["nonempty"]])
    assert sorted(p.name for p in files["nonempty"].iterdir()) == before and files["a_file"].read_text() == "x"
    refused(["export-minari", ds, "--out", files["a_file"] / "under"])
    refused(["export-minari", ds, "--out", ""])
    refused(["export-minari", ds, "--out", "/proc/xrl-export"], "/proc/xrl-export")
    refused(["export-minari", files["a_file"], "--out", files["out"] / "m1"], files["out"] / "m1")
    for bad in ["", "bad id!", "a/../b-v0", "x" * 300, "name", "ns/name-v", "ns/name-vx"]:
        refused(["export-minari", ds, "--out", files["out"] / "m2", "--dataset-id", bad], files["out"] / "m2")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only folder")
def test_export_minari_into_a_read_only_folder_is_refused(files, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(stat.S_IRUSR | stat.S_IXUSR)
    try:
        refused(["export-minari", files["dataset"], "--out", ro / "m"], ro / "m")
    finally:
        ro.chmod(stat.S_IRWXU)


@pytest.mark.parametrize("key", ["no-metadata", "bad-json", "a-list", "no-version", "binary"])
def test_import_minari_of_a_broken_folder_is_refused(files, key):
    out = files["out"] / "imp.parquet"
    refused(["import-minari", files["minari"] / key, "--out", out], out)


def test_import_minari_of_files_links_and_ids_is_refused(files):
    out = files["out"] / "imp.parquet"
    loops = files["agent_dirs"]["self-link"]
    for src in [files["a_file"], files["dataset"], loops, files["root"] / "missing", "no/such-v0", "../../etc",
                "x" * 3000, "", files["nonempty"]]:
        refused(["import-minari", src, "--out", out], out)
    for bad_out in [files["a_file"] / "x.parquet", files["nonempty"], files["out"] / "x.csv", ""]:
        refused(["import-minari", files["minari"] / "no-version", "--out", bad_out])


@FUZZ
@given(tree=st.dictionaries(st.sampled_from(["data/metadata.json", "data/main_data.hdf5", "data/episode_id=0/0.parquet",
                                             "metadata.json", "data/x"]),
                            st.one_of(st.binary(max_size=80), st.sampled_from([
                                b'{"minari_version": "0.5.0"}', b'{"minari_version": "0.5.0", "data_format": "arrow"}',
                                b'{"minari_version": "0.5.0", "data_format": "hdf5", "env_spec": "{}"}',
                                b'{"minari_version": 5, "total_episodes": -1}'])), min_size=1))
def test_import_minari_of_a_random_folder_is_refused_and_writes_nothing(files, tree, tmp_path_factory):
    d = tmp_path_factory.mktemp("rand_minari")
    for name, data in tree.items():
        (d / name).parent.mkdir(parents=True, exist_ok=True)
        (d / name).write_bytes(data)
    out = files["out"] / "rand.parquet"
    refused(["import-minari", d, "--out", out], out)


# -- zipped uploads (the dashboard's Bring your own page) --------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(cut=st.integers(0, 4000), flip=st.integers(0, 4000), byte=st.integers(0, 255))
def test_a_torn_or_flipped_zip_upload_is_unpacked_whole_or_refused(cut, flip, byte, tmp_path_factory):
    from xrl_core.explain.uploads import extract_zip

    root = tmp_path_factory.mktemp("torn")
    good = root / "good.zip"
    with zipfile.ZipFile(good, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr(f"run/{LL}.zip", bytes(range(256)) * 8)
        z.writestr(f"run/{LL}/config.yml", "normalize: false\n" * 20)
    data = bytearray(good.read_bytes())
    if flip < len(data):
        data[flip] = byte
    bad = root / "bad.zip"
    bad.write_bytes(bytes(data[: max(1, len(data) - cut)]))
    dest = root / "dest"
    try:
        top = extract_zip(bad, dest)
    except XRLError as exc:
        assert "\n" not in str(exc)
        assert not dest.exists(), "a refused upload left a half-unpacked folder"
        return
    # accepted: then every file it unpacked holds exactly the bytes zipped (the CRCs guard the data)
    zipped = {bytes(range(256)) * 8, b"normalize: false\n" * 20}
    assert Path(top).is_dir()
    assert all(p.read_bytes() in zipped for p in dest.rglob("*") if p.is_file())


# -- regressions: the bugs this fuzzing found --------------------------------------------------------------
def test_regression_a_failed_env_module_does_not_stay_in_the_environment(files, monkeypatch):
    """``--env-module xrlfz_raises`` used to leave XRL_ENV_MODULES=xrlfz_raises, so every later call failed too."""
    from xrl_core.envs.spec import load_env_modules

    monkeypatch.delenv("XRL_ENV_MODULES", raising=False)
    with pytest.raises(XRLError, match="RuntimeError"):
        load_env_modules(["xrlfz_raises"])
    assert "XRL_ENV_MODULES" not in os.environ
    assert load_env_modules([]) == []
    assert load_env_modules(["json"]) == ["json"] and os.environ["XRL_ENV_MODULES"] == "json"


def test_regression_an_env_module_calling_sys_exit_is_one_line(files):
    """``--env-module xrlfz_exits`` (a module that calls sys.exit) escaped main() as SystemExit: no error line."""
    assert "SystemExit: bye" in refused(["envs", "--env-module", "xrlfz_exits"])


def test_regression_an_empty_env_module_is_refused(files):
    """``--env-module ''`` was silently accepted (exit 0) and did nothing."""
    assert "empty" in refused(["envs", "--env-module", ""])


def test_regression_an_env_module_given_as_a_path_names_the_fix(files):
    """``--env-module ./m.py`` said 'TypeError: the package argument is required'; now it says what to pass."""
    assert "PYTHONPATH and give --env-module xrlfz_raises" in refused(["envs", "--env-module", "./xrlfz_raises.py"])


def test_regression_a_huge_chunk_size_is_refused_before_scoring(files):
    """``--chunk-episodes 99999999999999999999`` raised OverflowError mid-run, after the progress bar started."""
    assert "at most" in refused(["rank", "--env", LL, "--dataset", files["dataset"], "--stream", "--chunk-episodes",
                                 "99999999999999999999"])


def test_regression_an_empty_ray_address_does_not_start_a_local_cluster():
    """``--backend ray --ray-address ''`` was taken as no address: it started a local Ray cluster (5 s, exit 0)."""
    from xrl_core.engines.executors import make_executor

    for blank in ("", "   "):
        with pytest.raises(InvalidParameterError, match="empty"):
            make_executor("ray", None, blank)


def test_regression_an_overlong_ray_host_is_one_line():
    """``--ray-address xxx...x:6379`` (a 300-character label) raised UnicodeError from the idna codec."""
    from xrl_core.engines.executors import check_reachable

    with pytest.raises(InvalidParameterError, match="not a host name"):
        check_reachable("x" * 300 + ":6379")


@pytest.mark.parametrize("address", ["::1", "http://127.0.0.1:6379", "a b:6379", "127.0.0.1:\u0661\u0662"])
def test_regression_ray_addresses_that_only_failed_at_connect_are_refused_as_malformed(address):
    """Unbracketed IPv6, a scheme, a space or non-ASCII digits went on to a DNS lookup or a connect."""
    from xrl_core.engines.executors import parse_address

    with pytest.raises(InvalidParameterError, match="HOST:PORT"):
        parse_address(address)
    assert parse_address("[::1]:6379") == ("::1", 6379)
    assert parse_address("10.0.0.5:6379") == ("10.0.0.5", 6379)


def test_regression_an_out_folder_that_takes_no_files_is_refused_up_front(tmp_path):
    """``export-minari --out /proc/x``: os.access says yes to root, so it failed after the export started."""
    from xrl_core.foundations.errors import OutputPathError
    from xrl_core.foundations.io import check_writable
    from xrl_core.data.minari_io import check_export_dir

    if not Path("/proc/self").exists():
        pytest.skip("no /proc")
    with pytest.raises(OutputPathError, match="does not take new files"):
        check_export_dir("/proc/xrl-export")
    with pytest.raises(OutputPathError, match="does not take new files"):
        check_writable("/proc/xrl.parquet")
    assert check_writable(tmp_path / "fine.parquet") == tmp_path / "fine.parquet"
    assert list(tmp_path.iterdir()) == []  # the probe leaves nothing behind


def test_regression_an_args_yml_env_that_is_no_id_is_refused(files):
    """``args.yml`` with ``env: [1, 2]`` was ignored and the run's env guessed from the folder name."""
    out = files["out"] / "c.parquet"
    line = refused(["collect", "--env", LL, "--episodes", "1", "--agent", files["agent_dirs"]["args-env-a-list"],
                    "--out", out], out)
    assert "args.yml" in line and "not an environment id" in line


@pytest.mark.parametrize("sep", ["\r", "\x1e", "\x85", "\u2028", "\x0b"])
def test_regression_an_echoed_name_with_any_line_break_stays_one_line(files, sep):
    """``--env-module '/\\x1e0'`` printed three lines: the CLI joined only on \\n, not every break splitlines sees."""
    refused(["envs", "--env-module", f"/a{sep}b.py"])
    refused(["envs", "--bogus", f"x{sep}y"])


def test_regression_envs_all_with_ids_is_refused(files):
    """``xrl envs --all Nope-v0`` ignored the id and listed everything (exit 0)."""
    assert "--all" in refused(["envs", "--all", "Nope-v0"])
    assert "--all" in refused(["envs", "--all", "--json", LL])


def test_regression_envs_all_prints_no_gymnasium_warnings():
    """``xrl envs --all`` printed two lines of DeprecationWarning per outdated Gymnasium id (Ant-v2, ...)."""
    import subprocess

    proc = subprocess.run([sys.executable, "-m", "xrl_core.cli.main", "envs", "--all", "--json"], capture_output=True,
                          text=True, timeout=120, check=False)
    assert proc.returncode == 0 and "Warning" not in proc.stderr, proc.stderr[:500]


def test_regression_a_corrupt_deflate_stream_in_an_upload_is_one_line(tmp_path):
    """A zip whose deflated data had one byte set to 0 (offset 52) raised zlib.error and left a half-unpacked folder."""
    from xrl_core.explain.uploads import extract_zip

    good = tmp_path / "good.zip"
    with zipfile.ZipFile(good, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr(f"run/{LL}.zip", bytes(range(256)) * 8)
        z.writestr(f"run/{LL}/config.yml", "normalize: false\n" * 20)
    data = bytearray(good.read_bytes())
    data[52] = 0
    (tmp_path / "bad.zip").write_bytes(bytes(data))
    with pytest.raises(InvalidParameterError, match="corrupt"):
        extract_zip(tmp_path / "bad.zip", tmp_path / "dest")
    assert not (tmp_path / "dest").exists()


@pytest.fixture(scope="module")
def minari_export(files):
    pytest.importorskip("h5py")
    pytest.importorskip("minari")
    out = files["root"] / "minari_good"
    with contextlib.redirect_stderr(io.StringIO()):
        assert main(["export-minari", str(files["dataset"]), "--out", str(out)]) == 0
    return out


def test_regression_a_torn_hdf5_header_is_one_line(minari_export, tmp_path):
    """A Minari export with one byte of main_data.hdf5 flipped (offset 2484 here) raised h5py's
    RuntimeError 'Link visitation failed' out of import-minari; every flip in the header is now refused or read."""
    from xrl_core.foundations.errors import DatasetError
    from xrl_core.data.minari_io import check_hdf5_self_contained

    raw = (minari_export / "data" / "main_data.hdf5").read_bytes()
    data = tmp_path / "data"
    data.mkdir()
    for off in range(2300, 2700, 4):
        torn = bytearray(raw)
        torn[off] ^= 0xFF
        (data / "main_data.hdf5").write_bytes(bytes(torn))
        with contextlib.suppress(DatasetError):
            check_hdf5_self_contained(data)


@FUZZ
@given(off=st.integers(0, 8191), byte=st.integers(0, 255), cut=st.booleans())
def test_import_minari_of_a_torn_hdf5_is_refused_or_read_whole(files, minari_export, off, byte, cut, tmp_path_factory):
    d = tmp_path_factory.mktemp("torn_minari")
    shutil.copytree(minari_export, d, dirs_exist_ok=True)
    h5 = d / "data" / "main_data.hdf5"
    raw = bytearray(h5.read_bytes())
    raw[off] = byte
    h5.write_bytes(bytes(raw[: len(raw) // 2]) if cut else bytes(raw))
    out = files["out"] / "torn.parquet"
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(["import-minari", str(d), "--out", str(out)])
    text = err.getvalue()
    assert "Traceback" not in text
    if code == 0:  # HDF5 keeps no checksums: a flipped byte in the arrays may go unseen, and is then checked
        out.unlink()  # value by value (finite, inside the spaces) like any dataset
        return
    assert text.strip().splitlines()[-1].startswith("error: ") and not out.exists()
    assert not list(out.parent.glob(".torn*.tmp*"))


def test_regression_a_streamed_ranking_refuses_a_corrupt_value_before_scoring(files, tmp_path):
    """``rank --stream`` on a file with a NaN observation failed only after the scoring pass had started (its
    progress bar on stderr before the error); the file is now read through once first."""
    from _evil import bad_datasets

    bad = bad_datasets(files["dataset"], tmp_path, continuous=False)
    for key in ("nan_observation", "inf_reward", "out_of_range_action", "negative_seed"):
        refused(["rank", "--env", LL, "--dataset", bad[key], "--stream", "--chunk-episodes", "7"])
