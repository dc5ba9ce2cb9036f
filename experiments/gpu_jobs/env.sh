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
# a compilation cache brought back by an earlier call (same card kind and jax version hit it)
# (jaxcache.tgz, or its pieces jaxcache.tgz.00, .01, ... as pack_cache returns a larger one)
if ls .whl/cache/jaxcache.tgz* > /dev/null 2>&1; then mkdir -p /tmp/jaxcache && cat .whl/cache/jaxcache.tgz* | tar xz -C /tmp && echo "jax cache: $(ls /tmp/jaxcache | wc -l) entries carried"; fi
python -c "import jax, mujoco, mujoco.mjx, trimesh, matplotlib, jaxnav, mjx_envs; print('jax', jax.__version__, jax.devices())"
[ -d .whl/hf ] && python -c "import diffusers, torch; print('diffusers', diffusers.__version__, 'torch', torch.__version__)"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
# call at the end of a job: the cache back to this machine, in pieces of 15 MB (a returned file
# holds at most 16 MiB) if it fits 3 of them
pack_cache() { tar czf /tmp/jaxcache.tgz -C /tmp jaxcache && s=$(stat -c %s /tmp/jaxcache.tgz) && echo "jax cache: $(ls /tmp/jaxcache | wc -l) entries, $s bytes" && [ "$s" -lt 45000000 ] && split -b 15000000 -d /tmp/jaxcache.tgz $OUT/jaxcache.tgz.; }
