# source bench/gpu/setup.sh : on the device machine, collect the carried warp parts (one per call) and install once per warm machine
# (the warp wheel's files as an xz tar in two parts, .gpu/xa + .gpu/xb from build_carry.sh; or the
# wheel itself in three, .gpu/wa .gpu/wb .gpu/wc, as built before the twelfth session)
mkdir -p /tmp/site /tmp/wp
for d in .gpu/wa .gpu/wb .gpu/wc; do [ -d $d ] && cp $d/part_* /tmp/wp/; done
for d in .gpu/xa .gpu/xb; do [ -d $d ] && cp $d/xpart_* /tmp/wp/; done
if [ ! -f /tmp/site/.done ] && [ -f /tmp/wp/xpart_aa ] && [ -f /tmp/wp/xpart_ab ] && [ -d .whl ]; then
  cat /tmp/wp/xpart_aa /tmp/wp/xpart_ab | xz -dc | tar -C /tmp/site -xf - \
    && pip install -q --no-index --no-deps --target /tmp/site .whl/*.whl && touch /tmp/site/.done
fi
if [ ! -f /tmp/site/.done ] && [ -f /tmp/wp/part_aa ] && [ -f /tmp/wp/part_ab ] && [ -f /tmp/wp/part_ac ] && [ -d .whl ]; then
  cat /tmp/wp/part_aa /tmp/wp/part_ab /tmp/wp/part_ac > /tmp/wp/warp_lang-1.19.0-py3-none-manylinux_2_28_x86_64.whl
  pip install -q --no-index --no-deps --target /tmp/site .whl/*.whl /tmp/wp/warp_lang-1.19.0-py3-none-manylinux_2_28_x86_64.whl && touch /tmp/site/.done
fi
if [ -f .gpu/bundle.tar.xz ] && [ ! -d /tmp/bundle ]; then mkdir -p /tmp/bundle && tar -C /tmp/bundle -xJf .gpu/bundle.tar.xz; fi
# Warp's kernel cache from an earlier machine (`tables.sh warpcache` wrote it to $OUT as warpcache_a*;
# copied here into .gpu/wk): kernels found there are loaded instead of compiled (~300 s on a fresh
# machine); a kernel whose hash or card differs is still compiled, so a stale cache costs nothing
if ls .gpu/wk/warpcache_a* >/dev/null 2>&1 && [ ! -f $HOME/.cache/warp/.carried ]; then
  mkdir -p $HOME/.cache && cat .gpu/wk/warpcache_a* | xz -dc | tar -C $HOME/.cache -xf - && touch $HOME/.cache/warp/.carried
fi
# LIBERO-Plus's task list (--suite libero_plus) is read from its pinned wheel in forewam's cache
export FOREWAM_CACHE=/tmp/fwcache
if [ -d .gpu/lp ]; then mkdir -p $FOREWAM_CACHE/wheels && cp .gpu/lp/*.whl $FOREWAM_CACHE/wheels/; fi
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_PREALLOCATE=false JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache
ls /tmp/wp; ls /tmp/site | head -3; ls /tmp/bundle 2>/dev/null | wc -l
