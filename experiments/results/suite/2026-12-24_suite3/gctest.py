import gc, sys, time, os
sys.path.insert(0, "/work/wt-suite3/tests")
import conftest
import jax
jax.config.update("jax_enable_x64", True)
from test_tune import make, ones
from diffctrl import tune as tuning
if os.environ.get("GCMODE") == "freeze":
    gc.freeze()
elif os.environ.get("GCMODE") == "only_thresh":
    gc.set_threshold(100_000, 50, 1000)
elif os.environ.get("GCMODE") == "mid":
    gc.freeze(); gc.set_threshold(10_000, 20, 100)
elif os.environ.get("GCMODE") == "thresh":
    gc.freeze(); gc.set_threshold(100_000, 50, 1000)
p = make('tune.fields=["observer.ndo_c2", "controller.k1", "controller.K"]')
th, sc = p.initial_theta(), ones(p)
t0 = time.process_time()
for i in range(2):
    f = jax.jit(lambda t: tuning.value_and_grad(p, t, 0.05, sc, "forward"))
    tr = f.trace(th); low = tr.lower()
t1 = time.process_time()
comp = low.compile()
t2 = time.process_time()
print(os.environ.get("GCMODE"), "2x trace+lower cpu %.2f" % (t1 - t0), "compile cpu %.2f" % (t2 - t1), gc.get_stats()[2])
