"""θ-conditioned actor and twin critic: plain MLPs on the normalised belief features (which
include θ mapped to [-1, 1]), so one network pair serves the whole prior box."""

from __future__ import annotations

import torch
from torch import nn

# Rows per chunk of Actor.forward_split without gradients (the particle filter). Each layer's
# output (rows × 256 × 4 bytes) is then 2 MB, and the two threads of filters side by side keep
# theirs in the shared 32 MB L3 cache of a 2-core AMD EPYC: two filters of 500 simulated trials ×
# 128 particles (boosted) took 8.4–9.5 s side by side with 2048 rows against 9.1–10.3 s with 8192
# (three rounds, interleaved; the same results to the bit). The actor alone on 64 000 rows, two
# threads at once: 48–66 GFLOP/s each with 1024–3072 rows against 37–61 with 8192.
FORWARD_ROWS = 2048
# Actor.forward_grouped: a group with more first-layer units of mixed sign than this takes the
# plain product (its folded form would cost about as much).
GROUPED_MIXED_MAX = 96


def _linear(layer: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """layer(x) for a Linear (or a Sequential of them, Actor.projected's): the product, then the
    bias added in place, the same numbers. F.linear's addmm first copies the bias out to every row
    of its output: in the particle filter (rows of 2048 × 256, one thread) on an Intel Ice Lake that
    copy took 0.42 ms against the in-place add's 0.10, and the filter of 500 trials × 128 particles
    went from 6.8 s to 5.8 s (min of 5, interleaved). On an AMD Zen 2, whose addmm costs no more than
    the product, the in-place add costs 0.5 ms a layer and the filter took the same (6.9 s against
    6.9, min of 8)."""
    if isinstance(layer, nn.Sequential):
        for part in layer:
            x = _linear(part, x)
        return x
    return _affine(x, layer.weight, layer.bias)


def _affine(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """x Wᵀ + b, the bias added in place after the product (see _linear)."""
    out = torch.matmul(x, weight.T)
    return out if bias is None else out.add_(bias)


def mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """features (..., F) -> action (..., 2) in [-1, 1].

    a = tanh(m) · sigmoid(g): a direction-and-speed head m and a scalar gate g. Stopping
    (‖a‖ ≤ 0.1) is then one output going low, instead of two outputs having to land together
    in a small disc, which is what makes the stop learnable by regression and by TD3 alike.
    The initial gate and forward output are biased towards moving forwards.
    """

    def __init__(self, feature_dim: int, hidden: tuple[int, ...] = (256, 256), action_dim: int = 2):
        super().__init__()
        self.net = mlp([feature_dim, *hidden, action_dim + 1])
        with torch.no_grad():
            self.net[-1].bias[0] = 0.5
            self.net[-1].bias[-1] = 2.0

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        move, gate_logit = self.parts(features)
        return move * torch.sigmoid(gate_logit).unsqueeze(-1)

    def forward_split(
        self, belief_part: torch.Tensor, theta_unit: torch.Tensor, chunk_rows: int = FORWARD_ROWS
    ) -> torch.Tensor:
        """forward(cat(belief_part, theta_unit)) without building the concatenation.

        θ is the same for every particle and time step of a trial, so its share of the first
        layer, W_θ θ + b, is one bias per trial (theta_unit broadcastable to belief_part's batch).
        With one θ for the whole batch the bias goes inside the matmul; with no gradient wanted as
        well (the particle filter), the rows run in chunks of chunk_rows with ReLU in place, so the
        activations stay in cache (FORWARD_ROWS): 2.4× faster at 64000 rows than one product over all
        of them (hidden 256, one thread, an earlier machine).
        """
        k = belief_part.shape[-1]
        bias = self._theta_bias(theta_unit, k)  # (..., hidden) per trial
        weight = self.net[0].weight[:, :k]
        if bias.numel() != bias.shape[-1]:
            return self._after_first(belief_part @ weight.T + bias)
        bias = bias.reshape(-1)
        rows = belief_part.shape[:-1]
        if torch.is_grad_enabled() or belief_part[..., 0].numel() <= chunk_rows:
            return self._after_first(_affine(belief_part, weight, bias))
        flat = belief_part.reshape(-1, k)
        out = torch.empty((flat.shape[0], self.net[-1].out_features - 1), dtype=flat.dtype, device=flat.device)
        for i in range(0, flat.shape[0], chunk_rows):
            out[i : i + chunk_rows] = self._after_first(_affine(flat[i : i + chunk_rows], weight, bias))
        return out.reshape(*rows, -1)

    @torch.no_grad()
    def forward_grouped(
        self, belief_part: torch.Tensor, theta_unit: torch.Tensor, chunk_rows: int = FORWARD_ROWS
    ) -> torch.Tensor:
        """forward_split(belief_part (G, R, k), theta_unit) for groups of R rows that lie close
        together (the particle filter's: a trial's particles at one step), without gradients; the
        same function, rounded differently.

        The second layer's product is the network's cost (width² a row against the first layer's
        width × k, k = 14). Within a group most first-layer units have one sign on every row: on a
        simulated agent's filter (500 trials × 128 particles) 93 of 256 were positive on all of a
        trial's particles and 145 non-positive on all, a median 12 mixed. On a unit positive
        throughout, ReLU is the identity and the unit is affine in the row's k inputs, so those
        units' share of the product folds into one (width × k) matrix per group, W₂ D W₁; only the
        mixed units' share is a product per row. So a row costs width × (k + mixed) instead of
        width², and a group width² × (k + 1) once. Groups with more than GROUPED_MIXED_MAX mixed
        units (a trial's particles spread wide) take the plain product. theta_unit broadcastable to
        (G, 1, F − k)."""
        first, second = self.net[0], self.net[2]
        if not (isinstance(second, nn.Linear) and isinstance(self.net[1], nn.ReLU)):
            return self.forward_split(belief_part, theta_unit, chunk_rows)  # e.g. a projected actor
        groups, rows, k = belief_part.shape
        w1, w2 = first.weight[:, :k], second.weight  # (H, k), (H2, H)
        bias = self._theta_bias(theta_unit, k).reshape(-1, 1, w1.shape[0]).expand(groups, 1, -1)  # (G, 1, H)
        out = torch.empty(
            (groups, rows, self.net[-1].out_features - 1), dtype=belief_part.dtype, device=belief_part.device
        )
        step = max(1, chunk_rows // rows)
        for i in range(0, groups, step):
            x, c = belief_part[i : i + step], bias[i : i + step]  # (g, R, k), (g, 1, H)
            u = torch.matmul(x, w1.T).add_(c)  # the first layer's output before ReLU, (g, R, H)
            low, high = u.amin(1), u.amax(1)  # (g, H) each (aminmax over this dim is 10× slower)
            always = low > 0  # ReLU is the identity on these units, for every row of the group
            mixed = (high > 0) & ~always
            count = mixed.sum(1)  # (g,)
            heavy = count > GROUPED_MIXED_MAX
            if not bool(heavy.any()):
                z = self._folded_second(x, u, c, always, mixed, int(count.max()))
            else:
                z = torch.empty((x.shape[0], rows, w2.shape[0]), dtype=x.dtype, device=x.device)
                h = heavy.nonzero().squeeze(1)
                z[h] = _linear(second, u[h].relu_())
                light = (~heavy).nonzero().squeeze(1)
                if len(light):
                    z[light] = self._folded_second(
                        x[light], u[light], c[light], always[light], mixed[light], int(count[light].max())
                    )
            out[i : i + step] = self._after(z, 3)
        return out

    def _theta_bias(self, theta_unit: torch.Tensor, k: int) -> torch.Tensor:
        """θ's share of the first layer with its bias, W_θ θ + b (..., hidden): one per trial, the
        belief's k inputs taking the first k columns."""
        first = self.net[0]
        return theta_unit @ first.weight[:, k:].T + first.bias

    def _folded_second(
        self, x: torch.Tensor, u: torch.Tensor, c: torch.Tensor, always: torch.Tensor, mixed: torch.Tensor, width: int
    ) -> torch.Tensor:
        """The second layer's output before ReLU, (g, R, H2), from the rows x (g, R, k), the first
        layer's pre-activations u (g, R, H) and bias c (g, 1, H), folding the always-positive units
        (always (g, H)) into one matrix per group and taking the mixed units (mixed (g, H), at most
        `width` per group) as a product over them alone (see forward_grouped): one batched product
        of [x | 1 | relu(u_F)] (g, R, k + 1 + F) with [W₂ D W₁ | W₂ D c + b₂ | W₂[:, F]]ᵀ."""
        g, rows, k = x.shape
        w1 = self.net[0].weight[:, :k]
        w2, b2 = self.net[2].weight, self.net[2].bias
        hidden = w1.shape[0]
        # W₂ D [W₁ | c] for every group in one product (hidden × g(k + 1) columns).
        on = always.to(x.dtype).unsqueeze(-1)  # (g, H, 1)
        folded_in = torch.cat((on * w1, on * c.transpose(1, 2)), -1)  # (g, H, k + 1)
        fold = (
            (w2 @ folded_in.transpose(0, 1).reshape(hidden, -1)).view(-1, g, k + 1).permute(1, 2, 0)
        )  # (g, k + 1, H2)
        fold[:, k] += b2
        # The mixed units first (a stable sort keeps the order fixed); past a group's own count the
        # selection is zeroed, so the padding adds exact zeros.
        unit = torch.argsort(mixed.to(torch.uint8), dim=1, descending=True, stable=True)[:, :width]  # (g, F)
        keep = torch.gather(mixed, 1, unit).to(x.dtype).unsqueeze(1)  # (g, 1, F)
        h = torch.gather(u, 2, unit.unsqueeze(1).expand(-1, rows, -1)).relu_().mul_(keep)  # (g, R, F)
        inputs = torch.cat((x, torch.ones((g, rows, 1), dtype=x.dtype, device=x.device), h), -1)
        return torch.bmm(inputs, torch.cat((fold, w2.T[unit]), 1))

    def _after_first(self, x: torch.Tensor) -> torch.Tensor:
        """The rest of the network from the first layer's output, ReLU and the biases in place (a
        product's backward needs only its inputs and ReLU's only its output, so this is safe under
        autograd too, one allocation fewer per layer)."""
        return self._after(x, 1)

    def _after(self, x: torch.Tensor, start: int) -> torch.Tensor:
        """The network from layer `start` of net on (see _after_first), then the head."""
        for layer in self.net[start:]:
            x = x.relu_() if isinstance(layer, nn.ReLU) else _linear(layer, x)
        return self._head(x)

    def projected(self, belief_rows: torch.Tensor, theta_unit: torch.Tensor, rank: int) -> Actor:
        """A cheaper approximation of this actor, fitted to the inputs it will see: each hidden
        layer after the first (W: width × width) becomes Q Qᵀ W, two products through `rank`
        dimensions, with Q the top principal directions of W's output on the rows given
        (belief_rows (R, k) with theta_unit (R or 1, F − k), as forward_split takes them).

        The activations a trial's beliefs produce span few directions (θ is fixed, the belief
        features are 14): on the particle filter's μ* rows of a simulated agent (500 trials), the
        second layer's output had its 32nd eigenvalue 2·10⁻⁶ of its first, and rank 32 fitted to
        those rows put the actions within 0.012 σ_a of the actor's at the median, 0.18 σ_a at the
        99th percentile (σ_a 0.05). Fitted to that agent's rows and used at another agent's θ, the
        filter's mean effective sample size fell from 100 to 85 of 128 particles: hence fitted per
        use. Shares the original's other layers; a layer no wider than 2 × rank stays as it is."""
        layers = list(self.net)
        first = self.net[0]
        k = belief_rows.shape[-1]
        with torch.no_grad():
            x = torch.relu(belief_rows @ first.weight[:, :k].T + theta_unit @ first.weight[:, k:].T + first.bias)
            for i in range(2, len(layers) - 1, 2):  # the hidden Linear layers after the first
                layer = layers[i]
                if layer.out_features > 2 * rank:
                    gram = layer.weight @ (x.T @ x) @ layer.weight.T  # Σ z zᵀ of the outputs z = W x
                    q = torch.linalg.eigh(gram.double())[1][:, -rank:].to(x.dtype)  # (width, rank): the top ones
                    # skip_init: the weights are set next (and the global generator stays untouched)
                    down = nn.utils.skip_init(
                        nn.Linear, layer.in_features, rank, bias=False, dtype=x.dtype, device=x.device
                    )
                    up = nn.utils.skip_init(nn.Linear, rank, layer.out_features, dtype=x.dtype, device=x.device)
                    down.weight.copy_(q.T @ layer.weight)
                    up.weight.copy_(q)
                    up.bias.copy_(layer.bias)
                    layers[i] = nn.Sequential(down, up).requires_grad_(False)
                x = torch.relu(layer(x))  # the next layer fits to the exact activations
        approx = Actor.__new__(Actor)
        nn.Module.__init__(approx)
        approx.net = nn.Sequential(*layers)
        return approx

    @staticmethod
    def _head(out: torch.Tensor) -> torch.Tensor:
        return torch.tanh(out[..., :-1]) * torch.sigmoid(out[..., -1]).unsqueeze(-1)

    def parts(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(move (..., 2) in [-1, 1], gate logit (...)): a = move · sigmoid(gate)."""
        out = self.net(features)
        return torch.tanh(out[..., :-1]), out[..., -1]


class Critic(nn.Module):
    """Twin Q networks (TD3): (features (..., F), action (..., 2)) -> (Q1, Q2), each (...)."""

    def __init__(self, feature_dim: int, hidden: tuple[int, ...] = (256, 256), action_dim: int = 2):
        super().__init__()
        self.q1 = mlp([feature_dim + action_dim, *hidden, 1])
        self.q2 = mlp([feature_dim + action_dim, *hidden, 1])

    def forward(self, features: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat((features, action), -1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)

    def q1_only(self, features: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.q1(torch.cat((features, action), -1)).squeeze(-1)
