# source me: installs the carried wheels and sets the run environment
# does the image's own matplotlib / absl / etils do? (then .whl/extra need not be carried)
python -c "import matplotlib, absl, etils.epath, kiwisolver, contourpy; print('image has the extra packages: matplotlib', matplotlib.__version__)" 2>&1 | tail -1
pip install -q --no-deps --target /tmp/site .whl/core/*.whl > /tmp/pipinst.log 2>&1 || tail -5 /tmp/pipinst.log
if [ -d .whl/extra ]; then pip install -q --no-deps --target /tmp/site .whl/extra/*.whl > /tmp/pipextra.log 2>&1 || tail -5 /tmp/pipextra.log; fi
if [ -d .whl/hf ]; then  # diffusers for the PyTorch baseline; leave it out of calls that do not need it
pip install -q --no-deps --target /tmp/site_hf .whl/hf/*.whl > /tmp/piphf.log 2>&1 || tail -5 /tmp/piphf.log
# after the image's own packages, so that nothing it ships is shadowed
echo /tmp/site_hf > "$(python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')/zz_jaxnav_hf.pth" || export PYTHONPATH_TAIL=:/tmp/site_hf
fi
export PYTHONPATH=/tmp/site:$PWD$PYTHONPATH_TAIL PYTHONUNBUFFERED=1 MUJOCO_GL=disable
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache XLA_PYTHON_CLIENT_PREALLOCATE=false
export JAXNAV_TRACEBACK=1  # a device log keeps the traceback of an input error (jaxnav.cli)
# a compilation cache brought back by an earlier call (same card kind and jax version hit it)
# (the pieces jaxcache.tgz.00, .01, ... that pack_cache returns; else an older single jaxcache.tgz)
pieces=$(ls .whl/cache/jaxcache.tgz.[0-9][0-9] 2>/dev/null || ls .whl/cache/jaxcache.tgz 2>/dev/null)
if [ -n "$pieces" ]; then mkdir -p /tmp/jaxcache && cat $pieces | tar xz -C /tmp && echo "jax cache: $(ls /tmp/jaxcache | wc -l) entries carried"; fi
python -c "import jax, mujoco, mujoco.mjx, trimesh, matplotlib, jaxnav, mjx_envs; print('jax', jax.__version__, jax.devices())"
[ -d .whl/hf ] && python -c "import diffusers, torch; print('diffusers', diffusers.__version__, 'torch', torch.__version__)"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
# call at the end of a job: the cache back to this machine in pieces of 15 MB (a returned file
# holds at most 16 MiB), newest entries first (this call's programs) up to what a later call can
# carry beside the tree and .whl/core: 64 MiB in all, 2 MB spare; the tree as it will be once this
# call's run states ($OUT/run_state, packed before this) replace the committed ones
# `pack_cache PREFIX...` puts the entries of programs named PREFIX... (the next job's, e.g.
# $GRPO_PROGRAMS) first; newest first among them and among the rest
GRPO_PROGRAMS="jit_tick jit_scan_update jit_score jit_reset"  # jaxnav.collect's tick, update, train's score, env reset
EVAL_PROGRAMS="jit_step jit_reset jit_draw_part_noise"  # jaxnav.evaluate's policy step, env reset, noise
pack_cache() {
  rm -f $OUT/jaxcache.tgz.[0-9][0-9]  # pieces of an earlier pack in this call
  python - "$@" <<'PY' && split -b 15000000 -d /tmp/jaxcache.tgz $OUT/jaxcache.tgz.
import os, sys, tarfile
first = tuple(p + "-" for p in sys.argv[1:])
size = lambda p: sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(p) for f in fs) if os.path.isdir(p) else os.path.getsize(p)
local = {".git", ".whl", "runs", "__pycache__", ".pytest_cache"}  # not carried (or carried apart: .whl/core)
tree = sum(size(e.path) for e in os.scandir(".") if e.name not in local and not e.name.endswith(".egg-info"))
states = os.path.join(os.environ["OUT"], "run_state")
for name in [n for n in os.listdir(states) if n.endswith(".tgz")] if os.path.isdir(states) else []:
    committed = os.path.join("experiments/run_state", name)
    tree += size(os.path.join(states, name)) - (size(committed) if os.path.exists(committed) else 0)
root, budget = os.environ["JAX_COMPILATION_CACHE_DIR"], 64 * 2**20 - tree - size(".whl/core") - 2_000_000
kept, used = [], 0
for name in sorted(os.listdir(root), key=lambda n: (not n.startswith(first), -os.path.getmtime(os.path.join(root, n)))):
    n = size(os.path.join(root, name))
    if used + n <= budget:
        kept.append(name)
        used += n
with tarfile.open("/tmp/jaxcache.tgz", "w:gz") as tar:
    for name in kept:
        tar.add(os.path.join(root, name), arcname=os.path.join("jaxcache", name))
print(f"jax cache: {len(kept)} of {len(os.listdir(root))} entries packed, {used} bytes, {os.path.getsize('/tmp/jaxcache.tgz')} compressed")
PY
}
