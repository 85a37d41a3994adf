import sys, time; sys.path.insert(0,'/work/main')
import numpy as np
from scipy.optimize import least_squares
from airbrake_diag.vehicle import load_vehicle
from airbrake_diag.sim.scenarios import build_scenario
from airbrake_diag.sim.faults import FaultSpec, apply_to_params
from airbrake_diag.model import BrakeModel
from airbrake_diag.model.params import Faults
v=load_vehicle(); pa=v.model.flow.p_atm_pa
def sim(params, inp, sel):
    m=BrakeModel(params, t0_s=inp.t_s[sel][0], supply_pa=inp.supply_pa[sel][0])
    r=m.run_series(inp.t_s[sel], inp.pedal_force_n[sel], inp.plunger_m[sel], inp.supply_pa[sel])
    return (r.chamber_pa-pa)/1e3
def fit(meas, inp, sel, base):
    def res(th):
        p=base.replace_section("chamber", x_bmax_m=th[0]*1e-3).with_faults(Faults(flow_area_scale=th[1]))
        return sim(p, inp, sel)-meas
    t=time.process_time()
    r=least_squares(res, x0=[25.4,1.0], bounds=([15,0.05],[80,1.5]), x_scale=[10,0.2], diff_step=[1e-3,1e-3])
    J=r.jac; s2=np.sum(r.fun**2)/(len(meas)-2); cov=np.linalg.inv(J.T@J)*s2
    return r.x, np.sqrt(np.diag(cov)), r.nfev, time.process_time()-t
rng=np.random.default_rng(1)
for scen, sel in (("snap_100", slice(80, 700)), ("apply_exhaust_80", slice(80,700)), ("periodic_70", slice(80,600))):
  inp=build_scenario(scen, v.model)
  for stroke, flow, pert in ((25.4,1.0,0), (50.8,1.0,0),(44.5,1.0,0),(63.5,1.0,0),(25.4,0.6,0),(38,0.7,0),(50.8,1.0,0.05),(25.4,1.0,0.05)):
    plant=apply_to_params(v.model, FaultSpec(pushrod_contact_stroke_m=stroke*1e-3, flow_area_scale=flow, perturb_fraction=pert, seed=3))
    meas=np.round(sim(plant, inp, sel)+rng.normal(0,0.3,sel.stop-sel.start),1)
    x, sig, nfev, el = fit(meas, inp, sel, v.model)
    print(scen, stroke, flow, pert, "->", x.round(3), sig.round(3), nfev, f"{el:.2f}s")
