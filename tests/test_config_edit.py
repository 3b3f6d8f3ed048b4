"""servoflow.config.edit: in-place, comment-preserving, atomic updates of robot files."""
from __future__ import annotations

import difflib
import errno
import os
import re
import shutil
import stat
from pathlib import Path
from typing import Any

import pytest

from servoflow.config import edit
from servoflow.config import (
    ConfigEditError,
    ConfigError,
    FileChanged,
    example_config,
    load_config,
    update_entries,
    update_group_keys,
    update_joint_keys,
)


@pytest.fixture()
def arm(tmp_path: Path) -> Path:
    path = tmp_path / "robot.toml"
    shutil.copyfile(example_config("arm-dynamixel"), path)
    return path


def changed_lines(before: str, after: str) -> tuple[list[str], list[str]]:
    """(removed, added) lines between two texts."""
    removed, added = [], []
    for line in difflib.ndiff(before.splitlines(), after.splitlines()):
        if line.startswith("- "):
            removed.append(line[2:])
        elif line.startswith("+ "):
            added.append(line[2:])
    return removed, added


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name != "robot.toml")


def test_round_trip_changes_only_the_tuned_keys(arm: Path) -> None:
    before = arm.read_text()
    config = update_joint_keys(arm, "elbow", {"f": 2.5, "zeta": 0.65})
    after = arm.read_text()
    removed, added = changed_lines(before, after)
    assert removed == ["f = 2.0", "zeta = 0.8"]
    assert added == ["f = 2.5", "zeta = 0.65"]
    assert config.joint("elbow").f == 2.5 and config.joint("elbow").zeta == 0.65
    assert load_config(arm).joint("elbow").f == 2.5
    assert config.digest == load_config(arm).digest


def test_trailing_comment_keeps_its_column(arm: Path) -> None:
    before = arm.read_text()
    update_joint_keys(arm, "base_yaw", {"f": 1.75, "r": 0.125})
    removed, added = changed_lines(before, arm.read_text())
    assert removed == ["f = 1.5                           # Hz: how fast it follows",
                       "r = 0.0                           # initial response: 0 eases in, > 1 anticipates"]
    assert added == ["f = 1.75                          # Hz: how fast it follows",
                     "r = 0.125                         # initial response: 0 eases in, > 1 anticipates"]


def test_new_key_lands_in_its_joint_and_none_removes(arm: Path) -> None:
    before = arm.read_text()
    update_joint_keys(arm, "shoulder", {"offset": -3.5, "max_velocity": None})
    after = arm.read_text()
    removed, added = changed_lines(before, after)
    assert removed == ["max_velocity = 120.0"] and added == ["offset = -3.5"]
    config = load_config(arm)
    assert config.joint("shoulder").offset == -3.5 and config.joint("shoulder").max_velocity is None
    # The new line sits inside the shoulder's table, before the next [[joint]].
    lines = after.splitlines()
    at = lines.index("offset = -3.5")
    assert lines.index('name = "shoulder"') < at < lines.index('name = "elbow"')


def test_calibrate_style_update_of_several_joints_is_one_write(arm: Path) -> None:
    changes = {("joint", "wrist_pitch"): {"offset": 4.25, "min": -95.5, "max": 97.0},
               ("joint", "gripper"): {"offset": 11.0, "park": 2.0}}
    config = update_entries(arm, changes)
    assert (config.joint("wrist_pitch").min, config.joint("gripper").park) == (-95.5, 2.0)
    removed, added = changed_lines(example_config("arm-dynamixel").read_text(), arm.read_text())
    assert removed == ["min = -100.0", "max = 100.0",
                       "offset = 12.5                     # measured by `servoflow calibrate`",
                       "park = 0.0"]
    assert added == ["min = -95.5", "max = 97.0", "offset = 4.25",
                     "offset = 11.0                     # measured by `servoflow calibrate`",
                     "park = 2.0"]


def test_interleaved_groups_and_joints_stay_in_place(tmp_path: Path) -> None:
    # head.toml puts each [[group]] next to its joints; a tomlkit round trip would move them.
    path = tmp_path / "robot.toml"
    shutil.copyfile(example_config("head"), path)
    before = path.read_text()
    config = update_group_keys(path, "neck", {"zeta": 0.75, "method": "linear"})
    config = update_joint_keys(path, "eye_tilt", {"f": 5.0, "max_velocity": 600.0})
    assert (config.group("neck").zeta, config.group("neck").method) == (0.75, "linear")
    removed, added = changed_lines(before, path.read_text())
    assert removed == ["zeta = 0.6", 'method = "geodesic"               # smooth along the shortest rotation',
                       "f = 6.0"]
    assert added == ["zeta = 0.75", 'method = "linear"                 # smooth along the shortest rotation',
                     "f = 5.0", "max_velocity = 600.0"]
    # The new key went into eye_tilt's table, before the blank line and the next section.
    lines = path.read_text().splitlines()
    at = lines.index("max_velocity = 600.0")
    assert lines[at - 1] == "park = 0.0" and lines[at + 1] == "" and lines[at + 2] == "[[group]]"


def test_floats_are_written_short(arm: Path) -> None:
    update_joint_keys(arm, "elbow", {"zeta": 0.1 + 0.2})
    assert "zeta = 0.3\n" in arm.read_text()


def test_invalid_result_is_refused_and_file_untouched(arm: Path) -> None:
    before = arm.read_bytes()
    with pytest.raises(ConfigError) as info:
        update_joint_keys(arm, "elbow", {"f": -1.0})
    assert info.value.key == "joint[2] 'elbow'.f" and "must be greater than 0" in info.value.reason
    with pytest.raises(ConfigError) as info:
        update_joint_keys(arm, "elbow", {"zetta": 0.5})
    assert "did you mean 'zeta'?" in info.value.reason
    with pytest.raises(ConfigError) as info:
        update_joint_keys(arm, "elbow", {"min": 130.0})  # min above max
    assert info.value.key == "joint[2] 'elbow'.max"
    assert arm.read_bytes() == before
    assert leftovers(arm.parent) == []


def test_unknown_joint_and_bad_keys(arm: Path) -> None:
    with pytest.raises(ConfigError) as info:
        update_joint_keys(arm, "knee", {"f": 1.0})
    assert info.value.key == "joint 'knee'" and "base_yaw, shoulder, elbow" in info.value.reason
    with pytest.raises(ConfigError, match="cannot be changed this way"):
        update_joint_keys(arm, "elbow", {"name": "forearm"})
    with pytest.raises(ConfigError, match="cannot write a list"):
        update_joint_keys(arm, "elbow", {"f": [1.0]})  # type: ignore[dict-item]
    with pytest.raises(ConfigError, match="cannot edit this section"):
        update_entries(arm, {("daemon", "x"): {"rate_hz": 100}})


def test_non_finite_value_refused(arm: Path) -> None:
    before = arm.read_bytes()
    with pytest.raises(ConfigError, match="must be a finite number"):
        update_joint_keys(arm, "elbow", {"r": float("nan")})
    assert arm.read_bytes() == before


@pytest.mark.parametrize("failing", ["fsync", "replace"])
def test_failure_mid_write_leaves_the_original(arm: Path, monkeypatch: pytest.MonkeyPatch,
                                               failing: str) -> None:
    before = arm.read_bytes()

    def fail(*args: object) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, failing, fail)
    with pytest.raises(ConfigEditError) as info:
        update_joint_keys(arm, "elbow", {"f": 2.5})
    monkeypatch.undo()
    assert "No space left on device" in info.value.reason and "unchanged" in info.value.reason
    assert arm.read_bytes() == before
    assert leftovers(arm.parent) == []


def test_interrupt_mid_write_leaves_the_original(arm: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    before = arm.read_bytes()

    def interrupted(fd: int) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "fsync", interrupted)
    with pytest.raises(KeyboardInterrupt):
        update_joint_keys(arm, "elbow", {"f": 2.5})
    monkeypatch.undo()
    assert arm.read_bytes() == before and leftovers(arm.parent) == []


def test_refuses_when_file_changed_since_loaded(arm: Path) -> None:
    config = load_config(arm)
    edited = arm.read_text().replace("f = 2.0", "f = 2.2", 1)
    arm.write_text(edited)
    with pytest.raises(FileChanged) as info:
        update_joint_keys(arm, "elbow", {"f": 2.5}, expected_digest=config.digest)
    assert "changed on disk since it was loaded" in info.value.reason
    assert arm.read_text() == edited
    # With the digest of what is on disk now, the save goes through.
    fresh = load_config(arm)
    update_joint_keys(arm, "elbow", {"f": 2.5}, expected_digest=fresh.digest)
    assert load_config(arm).joint("elbow").f == 2.5


def test_refuses_when_file_changes_underneath_the_save(arm: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real_fsync = os.fsync
    editor_text = arm.read_text().replace("zeta = 0.8", "zeta = 0.85")

    def editor_saves_meanwhile(fd: int) -> None:
        real_fsync(fd)
        arm.write_text(editor_text)  # someone's editor writes while we are saving

    monkeypatch.setattr(os, "fsync", editor_saves_meanwhile)
    with pytest.raises(FileChanged, match="changed on disk while saving"):
        update_joint_keys(arm, "elbow", {"f": 2.5})
    monkeypatch.undo()
    assert arm.read_text() == editor_text  # their save is kept, ours is not merged in
    assert leftovers(arm.parent) == []


def test_symlink_is_kept_and_target_updated(tmp_path: Path) -> None:
    real = tmp_path / "robots" / "arm.toml"
    real.parent.mkdir()
    shutil.copyfile(example_config("arm-dynamixel"), real)
    link = tmp_path / "robot.toml"
    link.symlink_to(real)
    update_joint_keys(link, "elbow", {"f": 2.5})
    assert link.is_symlink()
    assert load_config(real).joint("elbow").f == 2.5


def test_permissions_and_line_endings_are_kept(arm: Path) -> None:
    arm.write_bytes(arm.read_bytes().replace(b"\n", b"\r\n"))
    arm.chmod(0o640)
    update_joint_keys(arm, "elbow", {"f": 2.5, "max_acceleration": 500.0})
    data = arm.read_bytes()
    assert b"f = 2.5\r\n" in data and b"max_acceleration = 500.0\r\n" in data
    assert data.count(b"\n") == data.count(b"\r\n")
    assert stat.S_IMODE(arm.stat().st_mode) == 0o640


def test_no_change_does_not_rewrite(arm: Path) -> None:
    before = arm.stat()
    update_joint_keys(arm, "elbow", {"f": 2.0})
    after = arm.stat()
    assert (before.st_ino, before.st_mtime_ns) == (after.st_ino, after.st_mtime_ns)


def test_inline_table_joints_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "robot.toml"
    path.write_text(
        'bus = [{name = "b", protocol = "dynamixel2", port = "/dev/x", baudrate = 57600}]\n'
        'joint = [{name = "j", bus = "b", id = 1, min = -1, max = 1, f = 1, zeta = 1, r = 0}]\n'
        "[daemon]\nrate_hz = 100\n"
    )
    before = path.read_bytes()
    with pytest.raises(ConfigError, match="inline tables cannot be edited in place"):
        update_joint_keys(path, "j", {"f": 3.0})
    assert path.read_bytes() == before


MINIMAL = (
    "[daemon]\nrate_hz = 100\n\n"
    "[[bus]]\nname = 'b'\nprotocol = 'dynamixel2'\nport = '/dev/x'\nbaudrate = 57600\n\n"
    "[[joint]]\nname = 'j'\nbus = 'b'\nid = 1\nmin = -1\nmax = 1\nf = 1\nzeta = 1\n"
    "r = 0"  # no newline at the end of the file
)


def test_file_without_final_newline(tmp_path: Path) -> None:
    path = tmp_path / "robot.toml"
    path.write_text(MINIMAL)
    update_joint_keys(path, "j", {"r": 0.5})
    assert path.read_text() == MINIMAL[:-1] + "0.5"
    update_joint_keys(path, "j", {"park": 0.25, "offset": 1.0})
    assert path.read_text().endswith("r = 0.5\npark = 0.25\noffset = 1.0\n")


TRICKY = """\
# [[joint]] in a comment is not a table
[[joint]]
name = "a"
note = '''
[[joint]]
f = 9
'''
f = 1.0  # "quoted # inside a comment"
label = "x # not a comment"

[[group]]
name = "g"
joints = [
  "a",   # first
  "b",
]

[[joint]]
name = "b"
f = 2.0
"""


def test_line_editor_is_not_fooled_by_strings_comments_and_multiline_values() -> None:
    # The line-level editor alone (no schema validation): headers inside strings and comments
    # are not tables, a multi-line array is one statement, quotes do not hide comments.
    out = edit._edit("t.toml", TRICKY, {("joint", "a"): {"f": 1.5, "zeta": 0.5},
                                        ("group", "g"): {"f": 3.0},
                                        ("joint", "b"): {"f": 2.5}})
    removed, added = changed_lines(TRICKY, out)
    assert removed == ['f = 1.0  # "quoted # inside a comment"', "f = 2.0"]
    assert added == ['f = 1.5  # "quoted # inside a comment"', "zeta = 0.5", "f = 3.0", "f = 2.5"]
    lines = out.splitlines()
    assert lines[lines.index("zeta = 0.5") - 1] == 'label = "x # not a comment"'
    assert lines[lines.index("f = 3.0") - 1] == "]"  # after the whole multi-line array
    with pytest.raises(ConfigEditError, match="spans several lines"):
        edit._edit("t.toml", TRICKY, {("group", "g"): {"joints": "a"}})


# -- temporary files of killed saves ----------------------------------------------------------

KILLED_SAVES = """
import os, signal, sys
from servoflow.config import edit

def killed(*args):
    os.kill(os.getpid(), signal.SIGKILL)  # between the temporary file and the rename

os.replace = killed
for _ in range(int(sys.argv[2])):
    pid = os.fork()
    if pid == 0:
        edit.update_joint_keys(sys.argv[1], "elbow", {"f": 2.5})
        os._exit(0)  # not reached
    os.waitpid(pid, 0)
"""


OUR_TEMPORARY = r"\.robot\.toml\.[a-z0-9_]{8}\.tmp"  # tempfile.mkstemp's names


def temporaries(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(".robot.toml."))


def test_next_save_removes_what_killed_saves_left(arm: Path) -> None:
    import subprocess
    import sys

    before = arm.read_bytes()
    subprocess.run([sys.executable, "-c", KILLED_SAVES, str(arm), "3"], check=True, timeout=60)
    litter = temporaries(arm.parent)
    # Each killed save had already removed its predecessor's file: they cannot pile up.
    assert len(litter) == 1 and re.fullmatch(OUR_TEMPORARY, litter[0])
    assert arm.read_bytes() == before
    update_joint_keys(arm, "elbow", {"zeta": 0.7})
    assert leftovers(arm.parent) == []
    config = load_config(arm)
    assert (config.joint("elbow").zeta, config.joint("elbow").f) == (0.7, 2.0)


def test_a_live_saver_keeps_its_temporary_file(arm: Path) -> None:
    """Another saver's temporary file is locked while it writes: the sweep leaves it."""
    import fcntl

    live = arm.parent / ".robot.toml.live0001.tmp"
    live.write_bytes(b"half written")
    with open(live, "rb") as held:
        fcntl.flock(held.fileno(), fcntl.LOCK_EX)
        update_joint_keys(arm, "elbow", {"f": 2.5})
        assert live.read_bytes() == b"half written"
    update_joint_keys(arm, "elbow", {"f": 2.75})  # its writer is gone now
    assert leftovers(arm.parent) == []


def test_the_writer_holds_its_lock_until_the_rename(arm: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import fcntl

    real_replace = os.replace
    checked: list[str] = []

    def other_saver_sweeps_first(src: str, dst: Path) -> None:
        edit._sweep_stale(Path(dst))  # what a concurrent save does at this moment
        assert os.path.exists(src)
        with open(src, "rb") as f, pytest.raises(BlockingIOError):
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        checked.append(os.path.basename(src))
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", other_saver_sweeps_first)
    update_joint_keys(arm, "elbow", {"f": 2.5})
    assert len(checked) == 1 and re.fullmatch(OUR_TEMPORARY, checked[0])
    assert load_config(arm).joint("elbow").f == 2.5 and leftovers(arm.parent) == []


def test_a_temporary_file_swept_before_it_was_locked_is_replaced(
        arm: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The moment between creating and locking: a sweep removes the unlocked file, the
    writer notices the name is gone and starts over with a new one."""
    real_mkstemp = edit.tempfile.mkstemp
    made: list[str] = []

    def swept_at_once(**kwargs: Any) -> tuple[int, str]:
        fd, tmp = real_mkstemp(**kwargs)
        made.append(tmp)
        if len(made) == 1:
            edit._sweep_stale(arm)
            assert not os.path.exists(tmp)
        return fd, tmp

    monkeypatch.setattr(edit.tempfile, "mkstemp", swept_at_once)
    update_joint_keys(arm, "elbow", {"f": 2.5})
    assert len(made) == 2
    assert load_config(arm).joint("elbow").f == 2.5 and leftovers(arm.parent) == []


def test_files_that_only_look_like_ours_are_never_touched(arm: Path) -> None:
    folder = arm.parent
    lookalikes = [".robot.toml.abcdefgh.tmp.bak", "robot.toml.abcdefgh.tmp",
                  ".robot.toml.abcdefg.tmp", ".robot.toml.abcdefghi.tmp", ".robot.toml.ABCDEFGH.tmp",
                  ".robot.tomlx.abcdefgh.tmp", ".arm.toml.abcdefgh.tmp", ".robot.toml.abcdefgh.tmpx",
                  ".robot.toml.abcdefgh.TMP", ".robot.toml.abc-efgh.tmp"]
    for n in lookalikes:
        (folder / n).write_text(n)
    (folder / "target.txt").write_text("keep")
    (folder / ".robot.toml.symlink0.tmp").symlink_to(folder / "target.txt")
    (folder / ".robot.toml.folder00.tmp").mkdir()
    update_joint_keys(arm, "elbow", {"f": 2.5})
    assert all((folder / n).read_text() == n for n in lookalikes)
    assert (folder / ".robot.toml.symlink0.tmp").is_symlink()
    assert (folder / "target.txt").read_text() == "keep"
    assert (folder / ".robot.toml.folder00.tmp").is_dir()
    assert load_config(arm).joint("elbow").f == 2.5
