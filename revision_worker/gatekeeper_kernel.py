"""The gatekeeper's check (:mod:`revision_worker.gatekeeper`) compiled with numba: the same rollouts, sets
and rule, as plain loops.

Why compiled: the numpy formulation is a few hundred small array operations per call, and numpy's fixed
cost per operation (a few microseconds) made the check cost several times a PIQP solve, for every vehicle
and every cycle. Here the loops run in tens of microseconds and stop at a candidate's first conflict.
:mod:`revision_worker.gatekeeper` stays the reference; ``tests/test_gatekeeper_kernel.py`` checks that both
give the same verdicts on random scenes.

Compiled once per machine (``cache=True`` writes the machine code next to this file's bytecode) and
loaded at import by :func:`warm_up`, so no control cycle ever waits for the compiler.

The road helpers (:func:`_project`, :func:`_pose_at`, :func:`_heading_at`, :func:`_lookahead_curvature`)
only read the path's arrays, so they are compiled without numba's reference counting (``_nrt=False``):
with it, every call increfs and decrefs each of its five to seven array arguments (atomic operations),
~60 of the ~90 ns a pose lookup cost, and the obstacle sets and the ego's backup look one up per
obstacle per step. The arithmetic is unchanged.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from revision_worker.gatekeeper import GatekeeperParams

__all__ = ["check", "check_each", "check_keeping_sets", "check_sets", "obstacle_sets", "params_vector",
           "warm_up"]


def params_vector(prm: GatekeeperParams) -> np.ndarray:
    """The parameters in the kernel's order."""
    return np.array([prm.hold_s, prm.lag_s, prm.dt_s, prm.max_horizon_s, prm.steer_rate_radps,
                     prm.brake_ratio, prm.lateral_ratio, prm.lateral_time_s, prm.sigma_k, prm.sigma_cap_ratio,
                     prm.clearance_ratio, prm.aligned_rad, prm.lane_change_ratio, prm.follower_angle_rad,
                     prm.toward_ratio, prm.standing_s, prm.response_s, prm.response_brake_ratio,
                     prm.toward_heading_rad, float(prm.cut_in_counts_standing), prm.cut_in_response_s,
                     float(prm.drive_off), prm.drive_off_lateral_ratio, prm.drive_off_steer_rad,
                     float(prm.side_followers_absolved), prm.toward_offset_ratio, prm.follower_offset_ratio,
                     float(prm.standing_toward_counts), float(prm.standing_no_deeper),
                     prm.standing_deeper_ratio, float(prm.accel_from_actual)],
                    dtype=np.float64)


@njit(cache=True)
def _arc(x0, y0, yaw0, v0, a, kappa, t):
    t_move = t
    if a < 0.0:
        t_move = min(t, v0 / max(-a, 1e-9))
    sigma = max(v0 * t_move + 0.5 * a * t_move * t_move, 0.0)
    dyaw = kappa * sigma
    if abs(dyaw) < 1e-6:
        sx = sigma * math.cos(yaw0 + 0.5 * dyaw)
        sy = sigma * math.sin(yaw0 + 0.5 * dyaw)
    else:
        sx = (math.sin(yaw0 + dyaw) - math.sin(yaw0)) / kappa
        sy = (math.cos(yaw0) - math.cos(yaw0 + dyaw)) / kappa
    return x0 + sx, y0 + sy, yaw0 + dyaw, max(v0 + a * t, 0.0)


@njit(cache=True)
def _hold_accel(accel_now, accel_cand, lag_s, hold_s):
    """``gatekeeper.hold_accel`` for one candidate: (mean over the hold, value at its end)."""
    if math.isnan(accel_now):
        return accel_cand, accel_cand
    lag = max(lag_s, 1e-6)
    decay = math.exp(-hold_s / lag)
    gap = accel_now - accel_cand
    return accel_cand + gap * lag * (1.0 - decay) / max(hold_s, 1e-9), accel_cand + gap * decay


@njit(cache=True)
def _hold_wheel(delta_now, delta_cand, rate_radps, hold_s):
    """``gatekeeper.hold_wheel`` for one candidate."""
    if math.isnan(delta_now):
        return math.tan(delta_cand), delta_cand
    gap = delta_cand - delta_now
    t_r = min(abs(gap) / max(rate_radps, 1e-9), hold_s)
    delta_end = delta_now + math.copysign(rate_radps * t_r, gap)
    mean = (0.5 * (delta_now + delta_end) * t_r + delta_end * (hold_s - t_r)) / max(hold_s, 1e-9)
    return math.tan(mean), delta_end


@njit(cache=True, _nrt=False)
def _project(px, py, start, seg_dir, seg_len, heading_v, cum, closed):
    """``ReferencePath.project``: (s, d, heading) of the nearest segment (exhaustive search)."""
    nseg = seg_len.shape[0]
    best = 0
    best_d2 = np.inf
    for k in range(nseg):
        rx = px - start[k, 0]
        ry = py - start[k, 1]
        t = rx * seg_dir[k, 0] + ry * seg_dir[k, 1]
        t = min(max(t, 0.0), seg_len[k])
        dx = rx - t * seg_dir[k, 0]
        dy = ry - t * seg_dir[k, 1]
        d2 = dx * dx + dy * dy
        if d2 < best_d2:
            best_d2 = d2
            best = k
    i = best
    ux, uy = seg_dir[i, 0], seg_dir[i, 1]
    along = (px - start[i, 0]) * ux + (py - start[i, 1]) * uy
    along_c = min(max(along, 0.0), seg_len[i])
    d = -(px - start[i, 0]) * uy + (py - start[i, 1]) * ux
    f = along_c / seg_len[i]
    heading = heading_v[i] + f * (heading_v[i + 1] - heading_v[i])
    extrapolate = (not closed) and ((i == 0 and along < 0.0) or (i == nseg - 1 and along > seg_len[i]))
    s = cum[i] + (along if extrapolate else along_c)
    return s, d, heading


@njit(cache=True, _nrt=False)
def _pose_at(s, d, start, seg_dir, seg_len, heading_v, cum, closed, length):
    """``ReferencePath.poses_at`` for one point."""
    nseg = seg_len.shape[0]
    if closed:
        s = s % length
    i = np.searchsorted(cum, s, side="right") - 1
    i = min(max(i, 0), nseg - 1)
    along = s - cum[i]
    f = min(max(along / seg_len[i], 0.0), 1.0)
    heading = heading_v[i] + f * (heading_v[i + 1] - heading_v[i])
    x = start[i, 0] + along * seg_dir[i, 0] - d * math.sin(heading)
    y = start[i, 1] + along * seg_dir[i, 1] + d * math.cos(heading)
    return x, y, heading


@njit(cache=True, _nrt=False)
def _heading_at(s, seg_len, heading_v, cum, closed, length):
    nseg = seg_len.shape[0]
    if closed:
        s = s % length
    i = np.searchsorted(cum, s, side="right") - 1
    i = min(max(i, 0), nseg - 1)
    f = min(max((s - cum[i]) / seg_len[i], 0.0), 1.0)
    return heading_v[i] + f * (heading_v[i + 1] - heading_v[i])


@njit(cache=True, _nrt=False)
def _lookahead_curvature(s, ell, seg_len, heading_v, cum, closed, length):
    """``gatekeeper.lookahead_curvature`` for one point."""
    d = (_heading_at(s + ell, seg_len, heading_v, cum, closed, length)
         - _heading_at(s, seg_len, heading_v, cum, closed, length))
    return (d - 2.0 * math.pi * math.floor(d / (2.0 * math.pi) + 0.5)) / ell


@njit(cache=True)
def _remainder(a):
    """``math.remainder(a, 2 pi)``: into [-pi, pi]."""
    return a - 2.0 * math.pi * math.floor(a / (2.0 * math.pi) + 0.5)


@njit(cache=True)
def _separation(ax, ay, ayaw, ahl, ahw, bx, by, byaw, bhl, bhw):
    """``gatekeeper.separation_m`` for one pair."""
    tx, ty = bx - ax, by - ay
    ca, sa, cb, sb = math.cos(ayaw), math.sin(ayaw), math.cos(byaw), math.sin(byaw)
    best = -np.inf
    for q in range(4):
        if q == 0:
            ux, uy = ca, sa
        elif q == 1:
            ux, uy = -sa, ca
        elif q == 2:
            ux, uy = cb, sb
        else:
            ux, uy = -sb, cb
        dist = abs(tx * ux + ty * uy)
        ra = ahl * abs(ca * ux + sa * uy) + ahw * abs(-sa * ux + ca * uy)
        rb = bhl * abs(cb * ux + sb * uy) + bhw * abs(-sb * ux + cb * uy)
        best = max(best, dist - ra - rb)
    return best


@njit(cache=True)
def _overlap(ax, ay, ayaw, ahl, ahw, bx, by, byaw, bhl, bhw):
    tx, ty = bx - ax, by - ay
    ca, sa, cb, sb = math.cos(ayaw), math.sin(ayaw), math.cos(byaw), math.sin(byaw)
    for q in range(4):
        if q == 0:
            ux, uy = ca, sa
        elif q == 1:
            ux, uy = -sa, ca
        elif q == 2:
            ux, uy = cb, sb
        else:
            ux, uy = -sb, cb
        dist = abs(tx * ux + ty * uy)
        ra = ahl * abs(ca * ux + sa * uy) + ahw * abs(-sa * ux + ca * uy)
        rb = bhl * abs(cb * ux + sb * uy) + bhw * abs(-sb * ux + cb * uy)
        if dist > ra + rb:
            return False
    return True


@njit(cache=True)
def check(ego, accel_min, cand_a, cand_t, obs, has_road, start, seg_dir, seg_len, heading_v, cum, closed,
          length, p, lateral_mps, steer_max, heading_err, n_steps, lanes, return_d):
    """Verdicts ``(verified, first_conflict_s, obstacle)`` of the candidates ``(cand_a, cand_t)``; the
    arguments are :func:`revision_worker.gatekeeper` inputs as arrays (road: ``ReferencePath.arrays()``,
    ignored when ``has_road`` is False; ``p``: :func:`params_vector`). :func:`obstacle_sets` then
    :func:`check_sets`. ``lanes``: the road's lane lines (increasing; empty: unknown); ``return_d``: the
    road offset the backup's wheel steers to (NaN: the offset it has; ``gatekeeper.ego_rollout``)."""
    sets_f, flags, side_s = obstacle_sets(ego, accel_min, obs, has_road, start, seg_dir, seg_len, heading_v,
                                          cum, closed, length, p, lateral_mps, heading_err, n_steps, lanes)
    return check_sets(ego, accel_min, cand_a, cand_t, sets_f, flags, side_s, has_road, start, seg_dir,
                      seg_len, heading_v, cum, closed, length, p, steer_max, n_steps, return_d)


@njit(cache=True)
def check_keeping_sets(ego, accel_min, cand_a, cand_t, obs, has_road, start, seg_dir, seg_len, heading_v, cum,
                       closed, length, p, lateral_mps, steer_max, heading_err, n_steps, lanes, return_d):
    """:func:`check`, also returning the sets: ``(verified, first_conflict_s, obstacle, (sets_f, flags,
    side_s))``; a gate's first check (one dispatch instead of two), its later ones :func:`check_sets`."""
    sets_f, flags, side_s = obstacle_sets(ego, accel_min, obs, has_road, start, seg_dir, seg_len, heading_v,
                                          cum, closed, length, p, lateral_mps, heading_err, n_steps, lanes)
    verified, first, which = check_sets(ego, accel_min, cand_a, cand_t, sets_f, flags, side_s, has_road,
                                        start, seg_dir, seg_len, heading_v, cum, closed, length, p, steer_max,
                                        n_steps, return_d)
    return verified, first, which, (sets_f, flags, side_s)


@njit(cache=True)
def _lane_of(d, lanes):
    """The index of the lane holding offset ``d`` (lane lines ``lanes``, increasing): lines below it."""
    k = 0
    for line in lanes:
        if line < d:
            k += 1
    return k


@njit(cache=True)
def obstacle_sets(ego, accel_min, obs, has_road, start, seg_dir, seg_len, heading_v, cum, closed, length, p,
                  lateral_mps, heading_err, n_steps, lanes):
    """The obstacles' motion sets and responsibility flags (``gatekeeper.obstacle_sets`` and the t = 0
    overlap of ``gatekeeper.verify``), as ``(sets_f, flags, side_s)``: ``sets_f`` (6, N, K + 1) the sets'
    x, y, yaw, half length, half width, circumradius; ``flags`` (5, N) considered, cut in, oncoming, side
    follower, off the ego's line; ``side_s`` (N,) the side (+1 left).

    They depend on neither the hold nor the clearance (``p[0]``, ``p[10]``), so one build serves every
    check of a gate (``core._Gate``: the fallback stages' several checks, the drive-through's longer
    hold, the contact-only checks). An obstacle not considered (a follower in the ego's lane, or already
    overlapping at t = 0) gets only its step 0: :func:`check_sets` reads nothing else of it, so its
    later steps are left unset."""
    dt = p[2]
    brake_ratio, lat_ratio, lat_time, sigma_k, sigma_cap = p[5], p[6], p[7], p[8], p[9]
    aligned, lc_ratio, foll_angle, toward_ratio = p[11], p[12], p[13], p[14]
    resp_s, b_r, toward_h = p[16], p[17] * -accel_min, p[18]
    cut_in_resp_s = p[20]
    x0, y0, yaw0, elen, ewid = ego[0], ego[1], ego[2], ego[4], ego[5]
    nk = n_steps + 1
    n = obs.shape[0]
    # ---- obstacle sets (N, K + 1)
    sets_f = np.empty((6, n, nk))
    sx_, sy_, syaw, shl, shw, srad = sets_f[0], sets_f[1], sets_f[2], sets_f[3], sets_f[4], sets_f[5]
    flags = np.zeros((5, n), dtype=np.bool_)
    considered, cut_in, oncoming_, side_f, off_line = flags[0], flags[1], flags[2], flags[3], flags[4]
    considered[:] = True  # side_f: side followers (gatekeeper.obstacle_sets)
    side_s = np.ones(n)
    ce, se = math.cos(yaw0), math.sin(yaw0)
    # the responsibility rule reads offsets across the road where both follow it
    # (gatekeeper.responsibility_lateral_m)
    ego_on_road = False
    d_ego = 0.0
    if has_road and abs(heading_err) <= aligned:
        s_ego, d_ego, _ = _project(x0, y0, start, seg_dir, seg_len, heading_v, cum, closed)
        ego_on_road = closed or 0.0 <= s_ego <= length
    for i in range(n):
        x, y, length_o, width, yaw = obs[i, 0], obs[i, 1], obs[i, 2], obs[i, 3], obs[i, 4]
        vx, vy = obs[i, 5], obs[i, 6]
        ax, ay, v_sig = obs[i, 7], obs[i, 8], obs[i, 9]
        if math.hypot(ax, ay) <= sigma_k * obs[i, 10]:  # within its noise: no acceleration
            ax = 0.0
            ay = 0.0
        speed = math.hypot(vx, vy)
        moving = speed > max(1e-3, sigma_k * v_sig)  # gatekeeper.moving_mask
        heading = math.atan2(vy, vx) if moving else yaw
        ch, sh = math.cos(heading), math.sin(heading)
        a_along = ax * ch + ay * sh
        brake = max(brake_ratio * -accel_min, -a_along)
        v_lo = max(speed - sigma_k * v_sig, 0.0)
        t_stop = v_lo / max(brake, 1e-6)
        v_hi = speed + sigma_k * v_sig
        a_hi = max(a_along, 0.0)
        aligned_road = False
        s0 = d0 = cos_psi = v_d = road_h = 0.0
        if has_road and moving:
            s0, d0, road_h = _project(x, y, start, seg_dir, seg_len, heading_v, cum, closed)
            dpsi = _remainder(heading - road_h)
            inside = closed or 0.0 <= s0 <= length  # beyond the window: its Frenet frame is made up
            if inside and not (aligned < abs(dpsi) < math.pi - aligned):
                aligned_road = True
                cos_psi = math.cos(dpsi)
                v_d = speed * math.sin(dpsi)
        d_lon = ce * (x - x0) + se * (y - y0)
        d_lat = d0 - d_ego if aligned_road and ego_on_road else ce * (y - y0) - se * (x - x0)
        same_dir = math.cos(heading - yaw0) >= math.cos(foll_angle)
        behind = same_dir and d_lon < 0.0
        # the ego moving over toward it (gatekeeper.moving_toward)
        sgn = 1.0 if d_lat > 0.0 else (-1.0 if d_lat < 0.0 else 0.0)
        drifting = lateral_mps * sgn > toward_ratio * ewid
        turned = math.sin(heading_err) * sgn > math.sin(toward_h)
        toward = (drifting or turned) and abs(d_lat) > p[25] * ewid
        # in the ego's own lane by the road's lane lines (gatekeeper.obstacle_sets): a move within it is
        # no cut-in, and one following in it is a follower however far off the ego's line
        same_lane = lanes.shape[0] > 0 and aligned_road and ego_on_road \
            and _lane_of(d0, lanes) == _lane_of(d_ego, lanes)
        toward = toward and not same_lane
        r_s = cut_in_resp_s if behind and toward else resp_s
        v_r = v_hi + a_hi * r_s
        rel = abs(_remainder(yaw - heading))
        box_yaw = yaw + math.pi if rel > 0.5 * math.pi else yaw
        sideways = rel > 0.25 * math.pi and rel < 0.75 * math.pi and moving
        l_along = width if sideways else length_o
        w_across = length_o if sideways else width
        cap = lc_ratio * width
        # responsibility: followers behind (gatekeeper.followers_behind)
        cut_in[i] = behind and toward
        oncoming_[i] = moving and (math.cos(heading - yaw0) <= -math.cos(foll_angle)
                                   or (aligned_road and cos_psi < 0.0))  # gatekeeper.oncoming_mask
        if same_dir and d_lon + 0.5 * length_o < -0.5 * elen and not toward:
            if same_lane or (abs(d_lat) < 0.5 * (ewid + width) and abs(d_lat) <= p[26] * ewid):
                considered[i] = False
            else:
                side_f[i] = True
        side_s[i] = 1.0 if d_lat >= 0.0 else -1.0
        off_line[i] = abs(d_lat) > p[25] * ewid
        for k in range(nk):
            tt = k * dt
            tm = min(tt, t_stop)
            s_lo = v_lo * tm - 0.5 * brake * tm * tm
            if behind:
                t_r = min(tt, r_s)
                s_hi = v_hi * t_r + 0.5 * a_hi * t_r * t_r
                tb = min(max(tt - r_s, 0.0), v_r / max(b_r, 1e-6))
                s_hi = max(s_hi + v_r * tb - 0.5 * b_r * tb * tb, s_lo)
            else:
                s_hi = v_hi * tt + 0.5 * a_hi * tt * tt
            s_mid = 0.5 * (s_lo + s_hi)
            ramp = min(tt / max(lat_time, 1e-6), 1.0)
            ramp = ramp * ramp * (3.0 - 2.0 * ramp)
            lat = (lat_ratio * width + min(sigma_k * v_sig * lat_time, sigma_cap * width)) * ramp
            shl[i, k] = 0.5 * l_along + 0.5 * (s_hi - s_lo)
            shw[i, k] = 0.5 * w_across + lat
            srad[i, k] = math.hypot(shl[i, k], shw[i, k])  # the set's circumradius (check_sets' near test)
            if aligned_road:
                d_t = d0 + min(max(v_d * tt, -cap), cap)
                rx, ry, th = _pose_at(s0 + cos_psi * s_mid, d_t, start, seg_dir, seg_len, heading_v, cum,
                                      closed, length)
                sx_[i, k] = rx
                sy_[i, k] = ry
                syaw[i, k] = th + (box_yaw - road_h)
            else:
                sx_[i, k] = x + s_mid * ch
                sy_[i, k] = y + s_mid * sh
                syaw[i, k] = heading if sideways else box_yaw
            if k == 0:  # already overlapping at t = 0 (gatekeeper.verify): not considered
                if considered[i] and _overlap(x0, y0, yaw0, 0.5 * elen, 0.5 * ewid, sx_[i, 0], sy_[i, 0],
                                              syaw[i, 0], shl[i, 0], shw[i, 0]):
                    considered[i] = False
                if not considered[i]:
                    break  # nothing reads its later steps
    return sets_f, flags, side_s


@njit(cache=True)
def check_sets(ego, accel_min, cand_a, cand_t, sets_f, flags, side_s, has_road, start, seg_dir, seg_len,
               heading_v, cum, closed, length, p, steer_max, n_steps, return_d):
    """:func:`check` on sets built by :func:`obstacle_sets` (with the same ``ego``, ``accel_min``, road
    and ``n_steps``; ``p`` may differ from theirs in the hold and the clearance only)."""
    hold, lag, dt, steer_rate = p[0], p[1], p[2], p[4]
    clear_ratio = p[10]
    cut_in_standing = p[19] > 0.5
    drive_off_tol, drive_off_steer = p[22] * ego[5], p[23]
    x0, y0, yaw0, v0, elen, ewid, wheelbase = ego[0], ego[1], ego[2], ego[3], ego[4], ego[5], ego[6]
    steps = n_steps  # gatekeeper.horizon_steps (with the oncoming traffic's arrival)
    nk = steps + 1
    c_n = cand_a.shape[0]
    n = sets_f.shape[1]
    verified = np.ones(c_n, dtype=np.bool_)
    first = np.full(c_n, np.inf)
    which = np.full(c_n, -1, dtype=np.int64)
    if n == 0:
        return verified, first, which
    sx_, sy_, syaw, shl, shw, srad = sets_f[0], sets_f[1], sets_f[2], sets_f[3], sets_f[4], sets_f[5]
    considered, cut_in, oncoming_, side_f, off_line = flags[0], flags[1], flags[2], flags[3], flags[4]
    side_abs = p[24] > 0.5
    standing_toward = p[27] > 0.5
    no_deeper, deeper_tol = p[28] > 0.5, p[29] * ego[5]
    ce, se = math.cos(yaw0), math.sin(yaw0)
    clear = clear_ratio * elen
    ehl, ehw = 0.5 * elen + clear, 0.5 * ewid + clear
    clear_n = np.full(n, clear)  # where the clearance is already eaten at t = 0, only contact counts
    for i in range(n):
        if considered[i] and _overlap(x0, y0, yaw0, ehl, ehw, sx_[i, 0], sy_[i, 0], syaw[i, 0], shl[i, 0],
                                      shw[i, 0]):
            clear_n[i] = 0.0
    r_e = math.hypot(ehl, ehw)
    # drive-off rule (gatekeeper.verify): the ego stands now; which obstacles are behind its centre
    drive_off = p[21] > 0.5 and v0 <= -accel_min * dt
    behind_ = np.zeros(n, dtype=np.bool_)
    side_ = np.zeros(n)
    for i in range(n if drive_off else 0):
        behind_[i] = (sx_[i, 0] - x0) * ce + (sy_[i, 0] - y0) * se < 0.0
        lat = -(sx_[i, 0] - x0) * se + (sy_[i, 0] - y0) * ce
        side_[i] = 1.0 if lat > 0.0 else (-1.0 if lat < 0.0 else 0.0)
    d_start = 0.0
    mu_start = 0.0
    if has_road:
        _, d_start, h_start = _project(x0, y0, start, seg_dir, seg_len, heading_v, cum, closed)
        mu_start = _remainder(yaw0 - h_start)
    reach0 = 0.5 * elen * abs(math.sin(mu_start)) + 0.5 * ewid * math.cos(mu_start)
    # ---- the ego's rollouts, candidate by candidate, stopping at the first conflict
    lag_ = max(lag, 1e-6)
    rate = steer_rate * dt
    steer_now = ego[7] if ego.shape[0] > 7 else np.nan
    accel_now = ego[8] if ego.shape[0] > 8 and p[30] > 0.5 else np.nan
    for c in range(c_n):
        a, a_end = _hold_accel(accel_now, cand_a[c], lag, hold)
        tan_hold, delta = _hold_wheel(steer_now, math.atan(cand_t[c]), steer_rate, hold)
        kappa = tan_hold / wheelbase
        x1, y1, yaw1, v1 = _arc(x0, y0, yaw0, v0, a, kappa, hold)
        s_f = d_f = mu = 0.0
        px, py, pyaw = x1, y1, yaw1
        if has_road:
            s_f, d_f, h1 = _project(x1, y1, start, seg_dir, seg_len, heading_v, cum, closed)
            mu = _remainder(yaw1 - h1)
        v_prev = v1
        stopped = v1 <= 0.0
        for k in range(nk):
            tt = k * dt
            if tt <= hold:
                ex, ey, eyaw, _ = _arc(x0, y0, yaw0, v0, a, kappa, tt)
                ev = max(v0 + a * tt, 0.0)
            else:
                tb = tt - hold
                v = max(v1 + accel_min * tb + (a_end - accel_min) * lag_ * (1.0 - math.exp(-tb / lag_)), 0.0)
                if stopped or v <= 0.0:
                    stopped = True
                    v = 0.0
                vm = 0.5 * (v + v_prev)
                v_prev = v
                ev = v
                if has_road:
                    kap = _lookahead_curvature(s_f, elen, seg_len, heading_v, cum, closed, length)
                    metric = max(1.0 - d_f * kap, 0.1)
                    target = math.atan(wheelbase * kap / metric) - mu
                    if not math.isnan(return_d):  # the Stanley term of road.lane_keeping_steer_rad
                        target -= math.atan2(d_f - return_d, vm + 0.5)
                    target = min(max(target, -steer_max), steer_max)
                    delta = delta + min(max(target - delta, -rate), rate)
                    mu = mu + (vm * math.tan(delta) / wheelbase - kap * vm * math.cos(mu) / metric) * dt
                    s_f = s_f + vm * math.cos(mu) / metric * dt
                    d_f = d_f + vm * math.sin(mu) * dt
                    ex, ey, th = _pose_at(s_f, d_f, start, seg_dir, seg_len, heading_v, cum, closed, length)
                    eyaw = th + mu
                else:
                    delta = delta + min(max(0.0 - delta, -rate), rate)
                    pyaw = pyaw + vm * math.tan(delta) / wheelbase * dt
                    px = px + vm * math.cos(pyaw) * dt
                    py = py + vm * math.sin(pyaw) * dt
                    ex, ey, eyaw = px, py, pyaw
            standing = ev <= 1e-6
            hit = -1
            for i in range(n):
                if not considered[i]:
                    continue
                dx = sx_[i, k] - ex
                dy = sy_[i, k] - ey
                near = r_e + srad[i, k]
                if abs(dx) > near or abs(dy) > near or math.hypot(dx, dy) > near:
                    continue  # (hypot >= each leg: the cheap tests decide the same)
                if not _overlap(ex, ey, eyaw, 0.5 * elen + clear_n[i], 0.5 * ewid + clear_n[i], sx_[i, k],
                                sy_[i, k], syaw[i, k], shl[i, k], shw[i, k]):
                    continue
                absolvable = not (cut_in_standing and cut_in[i]) and not oncoming_[i]
                away = standing
                if away and no_deeper and absolvable and _separation(
                        ex, ey, eyaw, 0.5 * elen, 0.5 * ewid, sx_[i, k], sy_[i, k], syaw[i, k], shl[i, k],
                        shw[i, k]) < _separation(x0, y0, yaw0, 0.5 * elen, 0.5 * ewid, sx_[i, k], sy_[i, k],
                                                 syaw[i, k], shl[i, k], shw[i, k]) - deeper_tol:
                    away = False  # standing deeper in the set than now (gatekeeper.standing_no_deeper)
                if drive_off and not away and behind_[i]:
                    lon_e = (ex - x0) * ce + (ey - y0) * se
                    lat_e = -(ex - x0) * se + (ey - y0) * ce
                    away = (lon_e >= 0.0 and lat_e * side_[i] <= drive_off_tol
                            and math.atan(cand_t[c]) * side_[i] <= drive_off_steer)
                toward_i = False  # gatekeeper._toward_side, gatekeeper.body_reach_m
                if (side_abs and side_f[i]) or (standing_toward and off_line[i] and away and absolvable):
                    if not has_road:
                        lat_k = -(ex - x0) * se + (ey - y0) * ce
                        mu_k = eyaw - yaw0
                    elif tt <= hold:
                        _, d_k, h_k = _project(ex, ey, start, seg_dir, seg_len, heading_v, cum, closed)
                        lat_k = d_k - d_start
                        mu_k = _remainder(eyaw - h_k)
                    else:
                        lat_k = d_f - d_start
                        mu_k = mu
                    reach = (lat_k * side_s[i] + 0.5 * elen * abs(math.sin(mu_k))
                             + 0.5 * ewid * math.cos(mu_k) - reach0)
                    # the wheel toward it, also beyond straightening along the road (gatekeeper._toward_side)
                    w_side = math.atan(cand_t[c]) * side_s[i]
                    toward_i = reach > drive_off_tol or \
                        min(w_side, w_side + mu_start * side_s[i]) > drive_off_steer
                if away and absolvable and not (standing_toward and off_line[i] and toward_i) \
                        and _overlap(x0, y0, yaw0, ehl, ehw, sx_[i, k], sy_[i, k], syaw[i, k], shl[i, k],
                                     shw[i, k]):
                    continue  # standing where it is now would overlap too: not the ego's doing
                if side_abs and side_f[i] and not toward_i:
                    continue  # a side follower the rollout has not moved toward
                hit = i
                break
            if hit >= 0:
                verified[c] = False
                first[c] = tt
                which[c] = hit
                break
    return verified, first, which


@njit(cache=True)
def check_each(ego, accel_min, cand_a, cand_t, obs, obs_off, path_of, starts, dirs, lens, heads, cums,
                seg_off, vert_off, closed, length, params, lateral, steer_max, heading_error, steps, lanes,
                n_lanes, return_d, out):
    """``out[v]``: vehicle ``v``'s candidate ``(cand_a[v], cand_t[v])`` verified by :func:`check` on its
    obstacles ``obs[obs_off[v]:obs_off[v + 1]]`` and its road (slot ``path_of[v]`` of the concatenated
    arrays); :func:`revision_worker.gate_batch_kernel.check_each` packs the arguments. Here, in the file of
    :func:`check`, because numba's cache sees only a function's own file: compiled in another file, it
    would keep an old ``check`` after this file changed."""
    for v in range(ego.shape[0]):
        p = path_of[v]
        s0, s1 = seg_off[p], seg_off[p + 1]
        v0, v1 = vert_off[p], vert_off[p + 1]
        verified, _, _ = check(ego[v], accel_min[v], cand_a[v:v + 1], cand_t[v:v + 1],
                               obs[obs_off[v]:obs_off[v + 1]], True, starts[s0:s1], dirs[s0:s1], lens[s0:s1],
                               heads[v0:v1], cums[v0:v1], closed[p], length[p], params, lateral[v],
                               steer_max[v], heading_error[v], steps[v], lanes[v, :n_lanes[v]], return_d[v])
        out[v] = verified[0]


def warm_up() -> None:
    """Compile (or load from the cache) now, with a tiny scene, not in the first control cycle."""
    ego = np.array([0.0, 0.0, 0.0, 10.0, 4.5, 1.8, 2.7])
    obs = np.array([[30.0, 0.0, 4.5, 1.8, 0.0, 5.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    pts = np.array([[-10.0, 0.0], [100.0, 0.0]])
    seg = np.diff(pts, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    args = (ego, -6.0, np.array([0.0]), np.array([0.0]), obs, True, pts[:-1], seg / seg_len[:, None],
            seg_len, np.zeros(2), np.array([0.0, seg_len[0]]), False, float(seg_len[0]),
            params_vector(GatekeeperParams()), 0.0, 0.5, 0.0, 40, np.array([1.75]), math.nan)
    check(*args)
    # core._Gate's entry points: the first check keeping the sets, the later ones on them
    *_, sets = check_keeping_sets(*args)
    check_sets(*args[:4], *sets, *args[5:14], args[15], args[17], args[19])
    # ... and a variant's own sets (core._Gate._ok_with: the estimated motion alone)
    obstacle_sets(args[0], args[1], *args[4:15], args[16], args[17], args[18])


warm_up()
