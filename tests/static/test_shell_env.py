"""env.sh as README promises it: sourceable under `set -u` from any directory, and it provides `cartpend`."""
import os
import pathlib
import subprocess

ROOT = pathlib.Path(__file__).resolve().parents[2]


def _clean_env(**extra):
    env = {"PATH": "/usr/local/bin:/usr/bin:/bin", "HOME": os.environ.get("HOME", "/tmp"),
           "ROS_DOMAIN_ID": os.environ["ROS_DOMAIN_ID"]}
    env.update(extra)
    return env


def _bash_u(script, env):
    return subprocess.run(["bash", "-u", "-e", "-c", script], cwd="/tmp", env=env,
                          capture_output=True, text=True, timeout=60)


def test_env_sh_under_set_u_from_tmp_gives_cartpend(tmp_path):
    script = f". {ROOT}/env.sh && cd {tmp_path} && cartpend --help && command -v cartpend && " \
             "python -c 'import cartpend_msgs.msg, cartpend_bringup.presets'"
    result = _bash_u(script, _clean_env(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST"))
    assert result.returncode == 0, result.stdout + result.stderr
    assert "usage: cartpend" in result.stdout
    assert "simulate" in result.stdout
    assert str(ROOT / "ros2_ws" / "install" / "cartpend_bringup") in result.stdout


def test_env_sh_defaults_discovery_to_localhost_and_keeps_a_choice():
    # Only echoes variables: starts no ROS process.
    result = _bash_u(f". {ROOT}/env.sh && echo \"range=$ROS_AUTOMATIC_DISCOVERY_RANGE\"", _clean_env())
    assert result.returncode == 0, result.stderr
    assert "range=LOCALHOST" in result.stdout
    result = _bash_u(f". {ROOT}/env.sh && echo \"range=$ROS_AUTOMATIC_DISCOVERY_RANGE\"",
                     _clean_env(ROS_AUTOMATIC_DISCOVERY_RANGE="OFF"))
    assert "range=OFF" in result.stdout


def test_env_sh_is_idempotent_and_puts_executables_on_path():
    script = (f". {ROOT}/env.sh && . {ROOT}/env.sh && "
              "echo \"$PATH\" | tr ':' '\\n' | sort | uniq -d | grep -c . || true; "
              f"ls {ROOT}/ros2_ws/install/cartpend_bringup/lib/cartpend_bringup/cartpend")
    result = _bash_u(script, _clean_env(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST"))
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines()[0] == "0", f"PATH has duplicates after sourcing twice: {result.stdout}"
