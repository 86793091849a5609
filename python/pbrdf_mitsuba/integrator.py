"""``polarized_prb``: path replay backpropagation that works in every JIT
variant, the polarized ones included.

Mitsuba's own ``prb`` assumes that a path's throughput commutes: it divides
the radiance still to come by the BSDF value of each vertex. Under
polarization the throughput is a product of Mueller matrices, so that ratio
does not exist (and ``prb`` stops in polarized variants with
``drjit.select(<Array444b>): Incompatible arguments`` from
``dr.relative_grad`` of a Mueller matrix). Here the path's contribution is
split at each vertex k as L = β_k (c_k + W_k r_{k+1}), with β_k the
throughput from the camera, c_k what the vertex adds (its emission and the
light sampled from it), W_k its sampled BSDF weight and r_{k+1} the Stokes
vector arriving from the next vertex. Reverse mode needs, at each vertex,
the adjoint a_k = β_kᵀ δL (a product from the camera side) and r_{k+1} (a
product from the light side), so it replays the path three times:

1. the path with c_k and W_k kept per vertex (first columns suffice:
   emitters are unpolarized);
2. r_k = c_k + W_k r_{k+1} from the last vertex back;
3. the path again, each vertex's c_k and W_k recomputed with derivative
   tracking and a_k · (c_k + W_k r_{k+1}) back-propagated.

The memory is the kept values: max_depth × (16 + 4) numbers per channel and
sample path (320 bytes per vertex in spectral variants), not the AD graph
of the path. Forward mode carries the throughput's tangent along the path
and keeps nothing. In unpolarized variants every product is per channel and
the integrator equals ``prb``.

Null surfaces (Mitsuba's ``polarizer`` and ``retarder`` sheets, as in the
rig's optics) are crossed as ``volpath`` does: light sampling multiplies
their transmission along the shadow ray, and a path crossing one neither
counts a bounce nor changes the vertex its light sampling weighs against.

Parameters: ``stokes`` (polarized variants: also the channels S0.R …
S3.B, as Mitsuba's ``stokes`` integrator writes them), ``max_depth``
(default 6; must be finite), ``rr_depth`` (default 5), ``hide_emitters``
(directly seen emitters are black, their surfaces still reflecting, as in
``path``), ``max_null`` (default 4: null surfaces one path or shadow ray
may cross; beyond that it is blocked).

Derivatives follow ``prb``'s detached sampling: shading, emitters and
moving geometry (not visibility edges); the Mueller matrix of a sampled
null or delta surface carries no derivative.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

NAME = "polarized_prb"


def _entries(m) -> list:
    """A Spectrum's unpolarized entries, row-major (16 for a Mueller matrix)."""
    return [m[i][j] for i in range(4) for j in range(4)] if mi.is_polarized else [m]


def _from_entries(entries: list, width: int):
    if not mi.is_polarized:
        return mi.Spectrum(entries[0])
    m = dr.zeros(mi.Spectrum, width)
    for k, e in enumerate(entries):
        m[k // 4][k % 4] = e
    return m


def _column(m) -> list:
    """The first column: the Stokes vector a Mueller matrix makes of unpolarized light."""
    return [m[i][0] for i in range(4)] if mi.is_polarized else [m]


def _mat_vec(m, v: list) -> list:
    if not mi.is_polarized:
        return [m * v[0]]
    return [sum(m[i][j] * v[j] for j in range(4)) for i in range(4)]


def _vec_mat(a: list, m) -> list:
    """aᵀ m."""
    if not mi.is_polarized:
        return [a[0] * m]
    return [sum(a[i] * m[i][j] for i in range(4)) for j in range(4)]


def _dot(a: list, v: list):
    return sum(x * y for x, y in zip(a, v))


def _add(a: list, b: list) -> list:
    return [x + y for x, y in zip(a, b)]


class _Slots:
    """Values kept per (path vertex, lane): spectra flattened to floats."""

    def __init__(self, lanes: int, slots: int, spectra: int):
        self.channels = dr.size_v(mi.UnpolarizedSpectrum)
        self.size = spectra * self.channels
        self.lanes = lanes
        n = lanes * slots * self.size
        if n >= 2**32:  # 32-bit indices; and tens of GB
            raise RuntimeError(
                f"{NAME}: reverse mode would keep {n * 4 / 2**30:.0f} GiB for {lanes} sample paths of up to "
                f"{slots} vertices; render the gradient with fewer samples per pass (spp), a smaller film, "
                "max_depth or max_null")
        self.buffer = dr.zeros(mi.Float, n)

    def _base(self, slot, lane):
        return (slot * self.lanes + lane) * self.size

    def put(self, slot, lane, spectra: list, active) -> None:
        base = self._base(slot, lane)
        for i, s in enumerate(spectra):
            for c in range(self.channels):
                dr.scatter(self.buffer, s[c], base + i * self.channels + c, active)

    def get(self, slot, lane, active) -> list:
        base = self._base(slot, lane)
        n = self.size // self.channels
        return [mi.UnpolarizedSpectrum(*[dr.gather(mi.Float, self.buffer, base + i * self.channels + c, active)
                                         for c in range(self.channels)]) for i in range(n)]


def _world(si, m, wo_local):
    """A BSDF value from (local wo, si.wi) into world Stokes bases."""
    return si.to_world_mueller(m, -wo_local, si.wi) if mi.is_polarized else m


def _mis(a, b):
    """The power heuristic's weight of a sample of pdf ``a`` against ``b``."""
    a2 = dr.square(a)
    w = a2 / (a2 + dr.square(b))
    return dr.select(dr.isfinite(w), w, 0.0)


def _area_jacobian(p, q, n, active):
    """dω/dA: solid angle at ``p`` per area at ``q`` (normal ``n``); 1 where inactive."""
    d = q - p
    dist2 = dr.squared_norm(d)
    return dr.select(active, dr.abs(dr.dot(n, d)) / (dist2 * dr.sqrt(dist2)), 1.0)


def _make_class(base):
    class PolarizedPRB(base):
        def __init__(self, props):
            super().__init__(props)
            if self.max_depth == 0xFFFFFFFF:
                raise ValueError(f"{NAME}: max_depth must be finite (it bounds the values kept per vertex "
                                 "for reverse mode); got -1")
            self.max_null = int(props.get("max_null", 4))
            self.stokes = bool(props.get("stokes", False))
            if self.stokes and not mi.is_polarized:
                raise ValueError(f"{NAME}: stokes=true needs a polarized variant (this is {mi.variant()})")
            if self.max_null < 0:
                raise ValueError(f"{NAME}: max_null must be >= 0, got {self.max_null}")

        def to_string(self):
            return (f"{NAME}[max_depth = {self.max_depth}, rr_depth = {self.rr_depth}, max_null = {self.max_null}, "
                    f"stokes = {self.stokes}]")

        def _slots(self) -> int:
            # real vertices, the null ones between them, and the escaped ray's emission
            return self.max_depth + self.max_null + 1

        # The sensor, for the Stokes images' frame (sample() is not given it).
        def _use(self, scene, sensor):
            self._sensor = scene.sensors()[sensor] if isinstance(sensor, int) else sensor
            return sensor

        def render(self, scene, sensor=0, *args, **kwargs):
            return super().render(scene, self._use(scene, sensor), *args, **kwargs)

        def render_forward(self, scene, params, sensor=0, *args, **kwargs):
            return super().render_forward(scene, params, self._use(scene, sensor), *args, **kwargs)

        def render_backward(self, scene, params, grad_in, sensor=0, *args, **kwargs):
            return super().render_backward(scene, params, grad_in, self._use(scene, sensor), *args, **kwargs)

        def aov_names(self):
            return [f"S{i}.{c}" for i in range(4) for c in "RGB"] if self.stokes else []

        def _stokes_images(self, stokes: list, ray) -> list:
            """The 12 Stokes channels of ``stokes`` (a first column) as the
            ``stokes`` integrator writes them: on the sensor's horizontal
            axis, in the film's colours. Linear in ``stokes``."""
            vertical = self._sensor.world_transform() @ mi.Vector3f(0, 1, 0)
            R = mi.mueller.rotate_stokes_basis(-ray.d, mi.mueller.stokes_basis(-ray.d), dr.cross(ray.d, vertical))
            out = []
            for i in range(4):
                s_i = sum(R[i][j] * stokes[j] for j in range(4))
                if mi.is_monochromatic:
                    rgb = mi.Color3f(s_i[0])
                elif mi.is_rgb:
                    rgb = mi.Color3f(s_i)
                else:  # the sensor drew the wavelengths from the RGB spectra's pdf
                    pdf = mi.pdf_rgb_spectrum(ray.wavelengths)
                    rgb = mi.spectrum_to_srgb(s_i * dr.select(pdf != 0, dr.rcp(pdf), 0), ray.wavelengths)
                out += [rgb.x, rgb.y, rgb.z]
            return out

        def sample_rays(self, scene, sensor, sampler):
            ray, weight, pos = super().sample_rays(scene, sensor, sampler)
            if not self.stokes:
                return ray, weight, pos
            # Mitsuba's render_forward and render_backward multiply the AOVs by
            # the ray's weight (in polarized variants a Mueller matrix, w·I),
            # which the film cannot take: the weight is applied to L in
            # sample() instead (the Stokes channels, like the stokes
            # integrator's, divide by the wavelengths' pdf).
            self._ray_weight = dr.detach(weight)
            return ray, mi.Float(1.0), pos

        def sample(self, mode, scene, sampler, ray, δL, state_in, active, δaovs=None, **kwargs):
            if mode != dr.ADMode.Backward:
                L, valid = self._walk(mode, scene, sampler, ray, active)
                if not self.stokes:
                    return L, valid, [], L
                return L * self._ray_weight, valid, self._stokes_images(_column(L), ray), L
            d = _column(δL)
            if self.stokes:
                d = [x * self._ray_weight[0][0] for x in d]
                if δaovs:
                    # the channels' adjoint on L's first column: their map is linear, its transpose by AD
                    with dr.resume_grad():
                        stokes = _column(dr.zeros(mi.Spectrum, dr.width(ray)))
                        dr.enable_grad(stokes)
                        images = self._stokes_images(stokes, dr.detach(ray))
                        dr.backward_from(sum(a * g for a, g in zip(images, δaovs)))
                        d = _add(d, dr.grad(stokes))
            lanes = dr.width(ray)
            lane = dr.arange(mi.UInt32, lanes)
            weight = _Slots(lanes, self._slots(), 16 if mi.is_polarized else 1)
            contrib = _Slots(lanes, self._slots(), 4 if mi.is_polarized else 1)
            L, valid, count = self._walk(dr.ADMode.Primal, scene, sampler.clone(), ray, active,
                                         keep=(lane, contrib, weight))
            dr.eval(contrib.buffer, weight.buffer, count)
            self._incoming(lane, contrib, weight, count)
            dr.eval(contrib.buffer)
            self._walk(dr.ADMode.Backward, scene, sampler, ray, active, adjoint=(lane, contrib, count, d))
            return L, valid, [], L

        @dr.syntax
        def _incoming(self, lane, contrib, weight, count):
            """r_k = c_k + W_k r_{k+1} from each lane's last vertex back,
            written over c_k."""
            k = mi.UInt32(count)
            r = _column(dr.zeros(mi.Spectrum, dr.width(lane)))
            while k > 0:
                k -= 1
                w = _from_entries(weight.get(k, lane, True), dr.width(lane))
                r = _add(contrib.get(k, lane, True), _mat_vec(w, r))
                contrib.put(k, lane, r, True)

        @dr.syntax
        def _transmittance(self, scene, si, target, active):
            """The null surfaces' Mueller product from ``target`` (a light
            sample) to ``si``; zero where something opaque, or more than
            max_null sheets, is in the way."""
            ray = si.spawn_ray_to(target)
            T = mi.Spectrum(1.0)
            T[~active] = 0.0
            crossed = mi.UInt32(0)
            while active:
                hit = scene.ray_intersect(ray, active)
                blocked = active & hit.is_valid()
                bsdf = hit.bsdf(ray)
                null = blocked & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Null) & (crossed < self.max_null)
                tn = bsdf.eval_null_transmission(hit, null)
                if dr.hint(mi.is_polarized, mode="scalar"):
                    tn = hit.to_world_mueller(tn, hit.wi, hit.wi)
                T[null] = T * tn
                T[blocked & ~null] = 0.0
                ray = hit.spawn_ray_to(target)
                crossed += 1
                active = null
            return T

        @dr.syntax
        def _walk(self, mode, scene, sampler, ray, active, keep=None, adjoint=None):
            """One path per lane. Primal: (L, valid), or with ``keep`` also each
            vertex's c and W and the lane's vertex count. Forward: (dL, valid).
            Backward (``adjoint``): back-propagates and returns (0, valid)."""
            diff = mode != dr.ADMode.Primal
            forward = mode == dr.ADMode.Forward
            ctx = mi.BSDFContext()
            width = dr.width(ray)

            ray = mi.Ray3f(dr.detach(ray))
            L = dr.zeros(mi.Spectrum, width)
            dL = dr.zeros(mi.Spectrum, width)  # forward: the radiance's tangent
            β = mi.Spectrum(1.0)
            dβ = dr.zeros(mi.Spectrum, width)  # forward: the throughput's tangent
            η = mi.Float(1.0)
            depth = mi.UInt32(0)  # real (non-null) vertices so far
            slot = mi.UInt32(0)  # all vertices so far
            active = mi.Bool(active)
            valid = mi.Bool(False)
            pi = scene.ray_intersect_preliminary(ray, coherent=True, active=active)
            # the previous vertex (for derivatives of its motion) and the last
            # real one (light sampling's MIS is against it)
            ray_prev = mi.Ray3f(ray)
            pi_prev = dr.zeros(mi.PreliminaryIntersection3f)
            si_real = dr.zeros(mi.SurfaceInteraction3f)
            pdf_real = mi.Float(1.0)
            delta_real = mi.Bool(True)

            while dr.hint(active, max_iterations=self._slots(), label=f"{NAME} ({mode.name})"):
                with dr.resume_grad(when=diff):
                    si = pi.compute_surface_interaction(ray, ray_flags=mi.RayFlags.All)
                    if dr.hint(diff, mode="scalar"):
                        # wi follows the previous vertex's motion (this one's own is in si)
                        si_prev = pi_prev.compute_surface_interaction(ray_prev, ray_flags=mi.RayFlags.Minimal)
                        wi = si.to_local(dr.normalize(si_prev.p - dr.detach(si.p)))
                        si.wi = dr.replace_grad(si.wi, dr.select(slot > 0, wi, si.wi))
                bsdf = si.bsdf(ray)
                valid |= si.is_valid() & (slot == 0)

                # ---- c: emission reached here, and light sampled from here ----
                ds = mi.DirectionSample3f(scene, si=si, ref=si_real)
                mis = _mis(pdf_real, scene.pdf_emitter_direction(si_real, ds, ~delta_real))
                shown = active & (depth > 0) if self.hide_emitters else active
                with dr.resume_grad(when=diff):
                    c = mis * ds.emitter.eval(si, shown)

                go_on = active & si.is_valid() & (depth + 1 < self.max_depth) & (slot + 1 < self._slots())
                em = go_on & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
                with dr.resume_grad(when=diff):
                    # attached: the sample moves with the light and with this point
                    ds_em, em_weight = scene.sample_emitter_direction(si, sampler.next_2d(), False, em)
                em &= ds_em.pdf != 0.0
                T = self._transmittance(scene, si, dr.detach(ds_em.p), em)
                with dr.resume_grad(when=diff):
                    wo_em = si.to_local(ds_em.d)
                    f_em, pdf_em = bsdf.eval_pdf(ctx, si, wo_em, em)
                    mis_em = dr.select(ds_em.delta, 1.0, _mis(dr.detach(ds_em.pdf), dr.detach(pdf_em)))
                    c += mis_em * (_world(si, f_em, wo_em) * (T * em_weight))

                # ---- W: the sampled continuation ----
                bs, w = bsdf.sample(ctx, si, sampler.next_1d(), sampler.next_2d(), go_on)
                w = _world(si, w, bs.wo)
                real = ~mi.has_flag(bs.sampled_type, mi.BSDFFlags.Null)
                η *= bs.eta
                β_max = dr.max(mi.unpolarized_spectrum(β * w))
                go_on &= β_max != 0
                rr = depth >= self.rr_depth
                rr_prob = dr.minimum(β_max * η**2, 0.95)
                rr &= real & (rr_prob > 0)  # (a zero throughput ends the path below)
                w[rr] *= dr.rcp(rr_prob)
                go_on &= ~rr | (sampler.next_1d() < rr_prob)
                ray_next = si.spawn_ray(si.to_world(bs.wo))
                pi_next = scene.ray_intersect_preliminary(ray_next, coherent=False, active=go_on)

                if dr.hint(diff, mode="scalar"):
                    si_next = pi_next.compute_surface_interaction(ray_next, ray_flags=mi.RayFlags.Minimal, active=go_on)
                    with dr.resume_grad():
                        # detached direction, attached value: the next point
                        # stays put while this one moves (area measure)
                        lands = go_on & si_next.is_valid()
                        J = _area_jacobian(si.p, si_next.p, si_next.n, lands)
                        wo_world = dr.replace_grad(ray_next.d, dr.select(lands, dr.normalize(si_next.p - si.p), ray_next.d))
                        wo = si.to_local(wo_world)
                        f = _world(si, bsdf.eval(ctx, si, wo, go_on), wo)
                        scale = dr.select(bs.pdf > 0, dr.rcp(bs.pdf), 0) * dr.select(rr, dr.rcp(rr_prob), 1.0)
                        smooth = go_on & ~mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta) & real
                        w = dr.replace_grad(w, dr.select(smooth, f * dr.detach(scale) * dr.relative_grad(J), w))

                        if dr.hint(forward, mode="scalar"):
                            dc, dw = dr.forward_to(c, w, flags=dr.ADFlag.Default | dr.ADFlag.AllowNoGrad)
                            dL += dβ * dr.detach(c) + β * dc
                            dβ = dβ * dr.detach(w) + β * dw
                        else:
                            lane, incoming, count, d = adjoint
                            r_next = incoming.get(slot + 1, lane, slot + 1 < count)
                            x = _add(_column(c), _mat_vec(w, r_next))
                            s = _dot(_vec_mat(d, dr.detach(β)), x)
                            if dr.hint(dr.grad_enabled(s), mode="scalar"):
                                dr.backward_from(s)

                if dr.hint(keep is not None, mode="scalar"):
                    lane, contrib, weight = keep
                    contrib.put(slot, lane, _column(c), active)
                    weight.put(slot, lane, _entries(w), active)

                c = dr.detach(c)
                w = dr.detach(w)
                if dr.hint(not diff, mode="scalar"):  # the derivative passes return no radiance
                    L += β * c
                β *= w
                si_real[real] = dr.detach(si, True)
                pdf_real[real] = bs.pdf
                delta_real[real] = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
                depth[real & si.is_valid()] += 1
                slot[active] += 1
                active = go_on
                pi_prev = pi
                ray_prev = ray
                pi = pi_next
                ray = ray_next

            if dr.hint(keep is not None, mode="scalar"):
                return L, valid, slot
            return (dL if forward else L), valid

    return PolarizedPRB


_classes: dict = {}


def _construct(props):
    # made when a scene is loaded, once per variant: Mitsuba re-imports its
    # AD integrators (the base class) whenever the variant changes
    variant = mi.variant()
    if variant not in _classes:
        from mitsuba.python.ad.integrators.common import RBIntegrator

        _classes[variant] = _make_class(RBIntegrator)
    return _classes[variant](props)


def register(old: str | None = None, new: str | None = None) -> None:
    """Registers ``polarized_prb`` for the current variant; done on import
    and at every change of variant (a Mitsuba variant callback). JIT variants
    only: Mitsuba's AD integrators need one."""
    variant = new or mi.variant()
    if variant and not variant.startswith("scalar"):
        mi.register_integrator(NAME, _construct)
