import viser, numpy as np, time
from hybridviz.ui.session import HeadlessOwner, Session
if __name__ == "__main__":
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        for sid, d in (("jig_hand", (-0.3, -0.1, 0)), ("two_robot_grasp", (0.2, 0.2, 0.5)), ("peg_in_hole", (0, -0.2, 0))):
            se = Session(HeadlessOwner(server), sid)
            p, a = se.analysis.T_world_ee
            ts = []
            for k in range(1, 31):
                f = k / 30
                t = time.perf_counter(); se.drag(p[0] + f*d[0], p[1] + f*d[1], a + f*d[2], snap=False); ts.append(time.perf_counter() - t)
            warm_end = se.motions(se.analysis)[0]
            t = time.perf_counter(); se.drag(p[0] + d[0], p[1] + d[1], a + d[2], snap=True); t_snap = time.perf_counter() - t
            full = se.motions(se.analysis)[0]
            print(sid, "drag median %.1f ms max %.1f ms, end %.1f ms" % (1e3*np.median(ts), 1e3*max(ts), 1e3*t_snap),
                  "warm vs full q diff", None if warm_end is None else np.abs(warm_end.q - full.q).max(), full.reached, full.reason[:40])
    finally:
        server.stop()
