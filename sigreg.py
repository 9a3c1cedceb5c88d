"""
SIGReg: Sketched Isotropic Gaussian Regularization (LeJEPA, Balestriero & LeCun 2025), the
anti-collapse term of AD-E2E-JEPA, Eq. (eq:sigreg) of the paper, with the settings of its
Appendix "SIGReg Configuration Details" (17 knots on [0, 3], M = 1024 directions).

The idea: embeddings should look like samples of an isotropic standard Gaussian. Checking that
in D dimensions is hard, but by Cramer-Wold it is enough that every 1-D projection <z, u> is
N(0, 1). So we project the batch on M random unit directions u^(m) and, per direction, run the
univariate Epps-Pulley test T, which compares the empirical characteristic function (ECF) of
the projections with the standard normal's, phi(t) = exp(-t^2 / 2). The paper's loss is

    L_SIGReg = 1 / (L M) * sum_{l=1..L} sum_{m=1..M} T({ <z_{l,b}, u^(m)> }_{b=1..B})    (eq:sigreg)

where l runs over the L = N H' W' independent groups (time steps x patch locations) and b over
the batch. The input is NOT centered or standardized: a wrong mean or scale is penalized too.

Usage (z is (L, B, D): L groups of B samples of dimension D; returns a float32 scalar):
    sigreg = SIGReg()                       # knots=17, t_max=3.0, num_directions=1024
    loss = mse + 0.09 * sigreg(z, generator=torch.Generator().manual_seed(step))
Under torchrun / DDP the batch dimension is split across ranks and the value and gradients are
those of the full global batch (see forward). Demo of the closed-form values: python sigreg.py
"""

import torch
import torch.distributed as dist


def epps_pulley_weights(knots=17, t_max=3.0):
    """Knots t_k = linspace(0, t_max, knots) and quadrature weights w_k, both (K,) float32."""
    t = torch.linspace(0.0, t_max, knots, dtype=torch.float64)
    dt = t_max / (knots - 1)
    # The integrand |ECF(t) - phi(t)|^2 is even in t, so the integral over [-t_max, t_max] is
    # twice the one over [0, t_max]. Trapezoid rule on [0, t_max]: dt/2 at the two ends, dt
    # inside; doubled: c_k * dt with c = 1 at the ends, 2 inside. Times the window exp(-t^2/2).
    # w = 0.1875, 0.368466, 0.349538, ..., 0.007184, 0.002083; sum 2.49967 (~ sqrt(2 pi)).
    c = torch.full((knots,), 2.0, dtype=torch.float64)
    c[0] = c[-1] = 1.0
    w = c * dt * torch.exp(-0.5 * t**2)
    return t.float(), w.float()


# On a CPU the knot loop below is memory-bound: each knot makes a few passes over an (L, B, M)
# tensor (2.6 MB at train.py's L = 40 groups, B = 64, M = 256), more than a core's L2 cache holds.
# Running it over chunks of groups that fit (~CPU_CHUNK elements) does the same arithmetic on every
# element in the same order -- bit-identical values and gradients. On 2 shared CPU cores that was
# as fast as the whole tensor while the host was quiet and ~2x faster while its memory was busy
# (python bench.py prints the ratio). A GPU takes the whole tensor at once: fewer launches.
CPU_CHUNK = 2**17


def group_chunk(x):
    """Groups per chunk for x (L, B, M): all L off the CPU, else ~CPU_CHUNK elements' worth."""
    L, B, M = x.shape
    return L if x.device.type != "cpu" else max(1, CPU_CHUNK // (B * M))


class _TrigSums(torch.autograd.Function):
    """sums[:, l, m, k] = sum_b (cos(t_k x_lbm), sin(t_k x_lbm)) for x (L, B, M), t (K,).

    The one-line version, torch.stack([(x[..., None] * t).cos().sum(1), ....sin().sum(1)]),
    materializes (L, B, M, K) tensors (178 MB at L=40, B=64, M=1024, K=17) and autograd keeps
    them for backward: on a CPU that is 80 % of a training step. Here we loop over the K knots
    and write the backward by hand, d/dx cos(t x) = -t sin(t x), d/dx sin(t x) = t cos(t x),
    recomputing cos/sin instead of storing them. Same values and gradients
    (tests/test_sigreg.py checks it against the one-liner), 5-10x faster on CPU.
    rows: groups per chunk (group_chunk(x) when None); any value gives the same bits.
    t0_is_zero: the caller's word that t[0] == 0 (SIGReg's knots are linspace(0, t_max)); asking
    t[0] here would stall a GPU on every call, waiting for the value to reach the host.
    """

    @staticmethod
    def forward(ctx, x, t, rows=None, t0_is_zero=False):
        ctx.save_for_backward(x, t)
        L, B, M = x.shape
        ctx.rows = rows = rows or group_chunk(x)
        # The first knot is t_0 = 0 (epps_pulley_weights): cos(0 x) = 1 and sin(0 x) = +-0 exactly,
        # so its sums are B and 0 (the loop's can be -0, which squares to the same 0 in SIGReg) and
        # its gradient term t_0 (...) adds only zeros. Filled in, not computed: SIGReg's value and
        # gradient are bit for bit those of the full loop (tested), for 1/K less work.
        ctx.k0 = k0 = int(t0_is_zero)
        out = x.new_empty(2, L, M, len(t))
        if k0:
            out[0, :, :, 0], out[1, :, :, 0] = B, 0.0
        for a in range(0, L, rows):
            xs = x[a:a + rows]                              # (rows, B, M): a cache-sized chunk
            for k in range(k0, len(t)):
                tx = xs * t[k]                              # (rows, B, M)
                out[0, a:a + rows, :, k] = tx.cos().sum(1)
                out[1, a:a + rows, :, k] = tx.sin().sum(1)
        return out

    @staticmethod
    def backward(ctx, g):                                   # g (2, L, M, K)
        x, t = ctx.saved_tensors
        rows = ctx.rows
        gx = torch.zeros_like(x)
        # dL/dx_lbm = sum_k t_k (g_s[l, m, k] cos(t_k x_lbm) - g_c[l, m, k] sin(t_k x_lbm)), knot by knot.
        # g with the knots before the directions, (2, L, K, M), so that each knot's (rows, 1, M) slice
        # broadcast over the batch is contiguous; and each product written into its own buffer (the
        # same operations in the same order as t_k * (g_s * cos - g_c * sin), so the same bits).
        # With the knot t_0 skipped: forward + backward ~1.2x faster than the expression written out at
        # train.py's shapes on 2 CPU cores (timed alternately, README Speed).
        gT = g.transpose(2, 3).contiguous()                 # (2, L, K, M)
        for a in range(0, x.shape[0], rows):
            xs, gs = x[a:a + rows], gx[a:a + rows]          # (rows, B, M) each; gs is gx's chunk
            for k in range(ctx.k0, len(t)):
                g_c, g_s = gT[0, a:a + rows, k, None], gT[1, a:a + rows, k, None]   # (rows, 1, M) each
                tx = xs * t[k]                              # (rows, B, M)
                c = tx.cos().mul_(g_s)                      # g_s cos(t x)
                c -= tx.sin_().mul_(g_c)                    # - g_c sin(t x)  (tx is not needed after)
                gs += c.mul_(t[k])                          # in place: gx's chunk
        return gx, None, None, None


def trig_sums_reference(x, t):
    """The readable (memory-hungry) version of _TrigSums, kept for the tests."""
    tx = x.unsqueeze(-1) * t                                # (L, B, M, K)
    return torch.stack([tx.cos().sum(dim=1), tx.sin().sum(dim=1)])


class _AllReduceSum(torch.autograd.Function):
    """y = sum over ranks of x, whose backward is again a sum over ranks of the incoming
    gradients (every rank's loss depends on every rank's x)."""

    @staticmethod
    def forward(ctx, x):
        y = x.clone()
        dist.all_reduce(y)
        return y

    @staticmethod
    def backward(ctx, g):
        g = g.clone()
        dist.all_reduce(g)
        return g


def _distributed():
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


class SIGReg(torch.nn.Module):
    def __init__(self, knots=17, t_max=3.0, num_directions=1024):
        super().__init__()
        assert knots >= 2 and t_max > 0 and num_directions >= 1, "need knots>=2, t_max>0, M>=1"
        self.num_directions = num_directions
        t, w = epps_pulley_weights(knots, t_max)
        # Buffers (not parameters) so that .to(device) moves them; not persistent, so they stay
        # out of checkpoints: they are a pure function of (knots, t_max).
        self.register_buffer("t", t, persistent=False)  # (K,)
        self.register_buffer("weights", w, persistent=False)  # (K,)
        self.register_buffer("phi", torch.exp(-0.5 * t**2), persistent=False)  # (K,) N(0,1) CF
        self.t0_is_zero = bool(t[0] == 0)  # known here, on the host, once (_TrigSums skips that knot)

    def forward(self, z, directions=None, generator=None):
        """
        z: (L, B, D) embeddings, L independent groups of B samples (the batch) of dimension D.
        directions: optional (D, M) matrix with unit columns. If None, M = num_directions
            columns are drawn from `generator` (a torch.Generator, any device) or, if that is
            None too, from the global RNG. Pass the same directions (or a generator seeded the
            same way, e.g. with the step) on every rank under DDP.
        Returns a 0-d tensor: the statistic averaged over groups and directions, in float32
        (float64 if z is float64).
        """
        if z.dim() != 3 or z.shape[1] < 2:
            raise ValueError(
                f"SIGReg expects z of shape (L, B, D) = (groups, batch, dim) with B >= 2, got "
                f"{tuple(z.shape)}. ---> HINT: for global embeddings (B, D) pass z[None]; for "
                f"patch embeddings (B, T, N, D) pass z.permute(1, 2, 0, 3).reshape(T * N, B, D)."
            )
        L, B, D = z.shape  # groups, (local) batch, embedding dim
        # Low precision (bf16/fp16) is not enough for cos/sin of t*x and N * tiny differences.
        dtype = torch.promote_types(z.dtype, torch.float32)
        z = z.to(dtype)
        distributed = _distributed()

        if directions is None:
            if distributed and generator is None:
                raise ValueError(
                    "SIGReg under torch.distributed needs the same directions on every rank, "
                    "but the global RNG usually differs per rank. ---> HINT: pass "
                    "generator=torch.Generator().manual_seed(step) (same seed on all ranks) "
                    "or pass directions=... explicitly."
                )
            # Gaussian columns normalized to unit length are uniform on the sphere S^{D-1}.
            # Drawn on the generator's own device (so a CPU generator works with CUDA inputs),
            # then moved; the clamp guards the (measure-zero) all-zero column.
            gen_device = generator.device if generator is not None else "cpu"
            u = torch.randn(D, self.num_directions, generator=generator, device=gen_device)
            directions = u / u.norm(dim=0, keepdim=True).clamp_min(1e-12)  # (D, M)
        if directions.dim() != 2 or directions.shape[0] != D:
            raise ValueError(
                f"directions must be (D, M) = ({D}, M) with unit columns, got "
                f"{tuple(directions.shape)}. ---> HINT: directions = u / u.norm(dim=0)"
            )
        directions = directions.to(device=z.device, dtype=dtype)
        t = self.t.to(device=z.device, dtype=dtype)  # (K,)
        w = self.weights.to(device=z.device, dtype=dtype)  # (K,)
        phi = self.phi.to(device=z.device, dtype=dtype)  # (K,)

        # Projections x_{l,b,m} = <z_{l,b}, u^(m)>, then the arguments t_k * x. In float32 also
        # inside a training step under torch.autocast (train.py's bf16 on GPUs): autocast would
        # run this matmul in bf16 and hand a rounded x (3 significant digits) to the trig sums.
        # (Everything after it is elementwise or a sum, which autocast leaves in float32.)
        with torch.autocast(z.device.type, enabled=False):
            x = z @ directions  # (L, B, M)
        # Sums over the batch of cos(t x) and sin(t x): the ECF's real and imaginary parts
        # before dividing by N. Stacked so that DDP needs a single collective.
        sums = _TrigSums.apply(x, t, None, self.t0_is_zero)  # (2, L, M, K) == trig_sums_reference(x, t)
        n = torch.tensor(float(B), device=z.device, dtype=dtype)  # samples in the batch

        if distributed:
            # The batch is split across ranks, but T is defined on the GLOBAL batch, so the
            # ECF is mean over all N = sum_r B_r samples: all-reduce the local sums and N.
            #  - Computing T per rank on the local batch instead would change the loss with
            #    the GPU count: T = N * (deviation) + (Gaussian floor), so its strength scales
            #    with the local N and a fixed lambda means something else on 1 vs 8 GPUs.
            #  - The plain dist.all_reduce is invisible to autograd: the gradient then flows
            #    only through this rank's own term, i.e. it is dT/dz_r, and DDP's gradient
            #    averaging divides it by the world size W: W times too small.
            #  - The autograd-aware all_reduce sums the gradient over ranks in backward. Every
            #    rank computes the same T, so each rank's z_r gets W * dT/dz_r, and DDP's mean
            #    over ranks brings the parameter gradient back to exactly dT/dtheta.
            # This is a collective: every rank must call forward, with the same L, M, K.
            # (torch.distributed.nn.functional.all_reduce does the same but is deprecated in
            # torch 2.13, and its suggested replacement has no autograd formula: using that
            # would silently bring back the wrong gradient. So we spell it out: _AllReduceSum.)
            sums = _AllReduceSum.apply(sums)  # (2, L, M, K) global sums, gradient-aware
            dist.all_reduce(n)  # no gradient needed for the count
        ecf_re, ecf_im = sums / n  # each (L, M, K): ECF(t_k) = mean_b exp(i t_k x_b)

        # Epps-Pulley: T = N * integral w(t) |ECF(t) - phi(t)|^2 dt
        #               ~ N * sum_k w_k [(Re ECF(t_k) - phi(t_k))^2 + (Im ECF(t_k))^2]
        # (phi is real: the standard normal is symmetric). The factor N makes T converge to a
        # distribution under H0 instead of shrinking like 1/N; it also means the non-Gaussian
        # part of T grows linearly with the batch size, which is why lambda is retuned with B.
        err = (ecf_re - phi) ** 2 + ecf_im**2  # (L, M, K)
        stat = n * (err * w).sum(dim=-1)  # (L, M): T for every group and direction
        # Eq. (eq:sigreg): average over the L groups and the M directions.
        return stat.mean()


if __name__ == "__main__":
    # Closed forms: for x_b ~ N(0, s^2) i.i.d., E ECF(t) = exp(-s^2 t^2 / 2) =: psi(t) and
    # E|ECF - phi|^2 = (psi - phi)^2 + (1 - psi^2) / N, so
    # E T = N sum_k w_k (psi_k - phi_k)^2 + sum_k w_k (1 - psi_k^2)
    torch.manual_seed(0)
    sigreg = SIGReg()
    t, w = epps_pulley_weights()
    print("weights", [round(v, 6) for v in w.tolist()], "sum", round(w.sum().item(), 5))
    L, B, D = 16, 128, 32
    for name, s in [("N(0, I)", 1.0), ("N(0, 4I)", 2.0), ("N(0, I/4)", 0.5), ("zeros", 0.0)]:
        psi, phi = torch.exp(-0.5 * s**2 * t**2), torch.exp(-0.5 * t**2)
        expected = B * (w * (psi - phi) ** 2).sum() + (w * (1 - psi**2)).sum()
        measured = sigreg(s * torch.randn(L, B, D))
        print(f"{name:10s} B={B}: closed form {expected.item():8.4f}, "
              f"measured {measured.item():8.4f}")
