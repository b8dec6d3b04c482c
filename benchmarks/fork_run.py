"""A what-if from the middle of a run: copy a ppgi_her.py run folder at its checkpoint into a new folder with some
settings changed, so that `python ppgi_her.py --resume NEW` goes on from the same learner, buffer, RNGs and env
states under the new settings, while the original goes on under its own. Two runs from one state differ only by the
change, not by a seed: the way to ask whether a setting matters late in training (say, the input clip once the policy
lifts) without paying for the first half of two runs.

Only settings that leave every array's shape as it is may change (a network's size, the buffer's, the envs' count
would not fit the checkpoint), and the new config must pass the script's own checks. The copy keeps progress.csv up
to the checkpoint (the rows after it are the original's), and `forked_from.json` records the source, its step and
the changes; `--resume` rewrites config.json and drops nothing of that file. `batch_size` is the critic's N only: the
Q term's M is `policy_batch_size` (a run from before that flag keeps its M = N).

    python benchmarks/fork_run.py runs/<run> runs/<new> --set norm_clip_positions=10 [--set her_k=16 ...]
"""

import json
import os
import pickle
import sys
from dataclasses import fields

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from cli import Parser, UsageError, usage_errors  # noqa: E402

# what a checkpoint's arrays and host state do not depend on (ppgi_her.py's Args fields)
CHANGEABLE = """nu nu_end nu_hold_epochs nu_step nu_step_every eta her her_k gamma gae_lambda critic_iters batch_size
    policy_batch_size critic_lr polyak clip_target action_l2 policy_lr pi_iters clip_coef target_kl kl_stop kl_estimate
    vf_lr v_iters ppo_correction norm_clip norm_clip_positions strong_exploration random_eps noise_eps n_eval_episodes
    checkpoint_every keep_checkpoints total_timesteps exp_name""".split()


def parse_sets(ph, pairs, config):
    """--set KEY=VALUE pairs as {key: value}, each value parsed as JSON (else a string) and of its field's kind."""
    out, floats = {}, {f.name for f in fields(ph.Args) if "float" in str(f.type)}
    for pair in pairs:
        key, eq, text = pair.partition("=")
        if not eq or key not in CHANGEABLE:
            raise UsageError(f"--set {pair}: expected KEY=VALUE with KEY one of {', '.join(CHANGEABLE)}")
        try:
            value = json.loads(text)
        except ValueError:
            value = text
        old = config.get(key)
        if isinstance(old, bool) != isinstance(value, bool) and old is not None:
            raise UsageError(f"--set {pair}: {key} is {old!r} in the run, not a value of that kind")
        if type(old) is int and key not in floats and type(value) not in (int, type(None)):  # a count, or unset
            raise UsageError(f"--set {pair}: {key} is a whole number ({old} in the run)")
        out[key] = float(value) if key in floats and type(value) is int else value
    return out


def fork(ph, src, dst, pairs):
    """Copy src's config, checkpoint and progress.csv (to the checkpoint) into dst with the --set pairs changed;
    returns the checkpoint's step."""
    ckpt = os.path.join(src, ph.CHECKPOINT)
    try:
        cfg = ph.read_config(src)  # a ppgi_her.py run folder
    except ph.UsageError as e:
        raise UsageError(str(e)) from None
    changes = parse_sets(ph, pairs, cfg)
    if not os.path.isfile(ckpt):
        raise UsageError(f"no checkpoint in {src}: nothing to fork")
    if os.path.exists(dst):
        raise UsageError(f"{dst} exists: the fork goes into a new folder")
    try:
        with open(ckpt, "rb") as f:
            saved = pickle.load(f)
    except Exception:
        raise UsageError(f"cannot read {ckpt}: it is truncated or not a checkpoint") from None
    new, names = cfg | changes, [f.name for f in fields(ph.Args)]
    missing = [k for k in names if k not in new]
    if missing:  # as --resume would refuse it
        raise UsageError(f"{src}/config.json has no {missing[0]}: it was written by another version of ppgi_her.py")
    try:  # the script's own checks on the new config (ranges, combinations)
        ph.check_args(ph.Args(**{k: new[k] for k in names}))
    except (ph.UsageError, TypeError) as e:
        raise UsageError(f"the changed config: {e}") from None
    progress = os.path.join(src, "progress.csv")
    if not os.path.isfile(progress) or os.path.getsize(progress) < saved["progress_bytes"]:  # --resume would refuse
        raise UsageError(f"{progress} is missing or shorter than its checkpoint: the rows it continues are lost")
    with open(progress, "rb") as f:
        head = f.read(saved["progress_bytes"])
    saved["config"] = ph.with_added(saved["config"]) | changes  # a field added since filled as in config.json
    record = dict(source=os.path.abspath(src), global_step=saved["global_step"], changes=changes)
    out = lambda name: os.path.join(dst, name)  # the script's write_atomic makes the folder and writes each file whole
    ph.write_atomic(out("progress.csv"), lambda f: f.write(head))
    ph.write_atomic(out(ph.CHECKPOINT), lambda f: pickle.dump(saved, f, protocol=pickle.HIGHEST_PROTOCOL))
    ph.write_atomic(out("config.json"), lambda f: json.dump(new, f, indent=2), "w")
    ph.write_atomic(out("forked_from.json"), lambda f: json.dump(record, f, indent=2), "w")
    return saved["global_step"]


def main(argv=None):
    p = Parser(description=__doc__.split("\n\n")[0])
    p.add_argument("src", help="a ppgi_her.py run folder with a checkpoint")
    p.add_argument("dst", help="the new run folder (must not exist)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a setting to change (repeat)")
    with usage_errors("fork_run.py"):
        a = p.parse_args(argv)
        if not a.set:
            raise UsageError("nothing to change: give at least one --set KEY=VALUE")
        import ppgi_her as ph  # noqa: PLC0415

        if not os.path.isdir(a.src):
            raise UsageError(f"no run folder {a.src}")
        step = fork(ph, a.src, a.dst, a.set)
        print(f"forked {a.src} at step {step} into {a.dst}; go on with: python ppgi_her.py --resume {a.dst}")


if __name__ == "__main__":
    main()
