"""GLOBEX-MetaCURE's context model: GLOBEX's global-local pair in place of MetaCURE's sequence encoder
(GLOBEX paper section V-C; SPEC_METACURE section 8 lists the open choices, README the ones taken).

The same surface as MetaCURE's (globex_jax/algos/metacure/context.py). Here:
- pi_e's belief at a step is [mu_g, var_g, mu_l, var_l]: the global posterior (GLOBEX's product of Gaussians,
  SPEC section 1) of every transition of the meta-episode so far (N(0, I) before the first), and the local
  posterior q_l(. | c_{t-1}) of the previous transition (q_l(. | 0) at an episode start; N(0, I) with
  local_init=normal). The intrinsic reward's D_r and D_s see the same tuple.
- pi sees [z_g, z_l] samples, as GLOBEX's policy: z_g from the posterior of all exploration transitions, fixed for
  the episode; z_l resampled after every step from q_l(. | c_t).
- In training, row j of a context sequence c_0..c_{N-1} (a stored pi_e path) pairs with the belief b_j: the global
  posterior of c_0..c_{j-1} (b_0 = N(0, I)) and q_l(. | c_{j-1}) (the row's stored predecessor); b'_j adds c_j to
  the global part and takes q_l(. | c_j). z_j ~ the global part of b_j is pi's z_g for RL row j, with gradient
  from L_Q into f_g; z_l of the RL rows is GLOBEX's (stop-gradient, from their own stored contexts).
- The encoders train on GLOBEX's loss (SPEC section 2) over the context rows, with the full context's z_g (one
  sample per task) in the transition loss, KL_g and L_MI, plus L_Q; vCLUB takes its own step first.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from globex_jax import losses
from globex_jax.config import use_next_obs
from globex_jax.networks import MLP, ClubNet, GaussianEncoder
from globex_jax.replay import context_vector, transition_context
from globex_jax.trainer import adam_step


def prefix_posteriors(mu, var):
    """Products of Gaussians of every prefix of N factors (axis -2).

    mu, var: [..., N, L]. Returns (pre_mu, pre_var, post_mu, post_var) [..., N, L]: pre_j of factors 0..j-1
    (pre_0 = N(0, I)), post_j of factors 0..j (post_{N-1} is the whole context's posterior).
    """
    prec = 1.0 / var
    s_prec, s_mu = jnp.cumsum(prec, axis=-2), jnp.cumsum(mu * prec, axis=-2)
    post_var = 1.0 / s_prec
    post_mu = post_var * s_mu
    first = lambda x, fill: jnp.concatenate([jnp.full_like(x[..., :1, :], fill), x[..., :-1, :]], -2)  # noqa: E731
    return first(post_mu, 0.0), first(post_var, 1.0), post_mu, post_var


class GlobalLocalContext:
    encoder_keys = ("enc_g", "enc_l", "dec")
    loss_names = ("transition", "kl_g", "kl_l", "mi")
    pre_loss_names = ("club",)

    def __init__(self, cfg, env, dtype=jnp.float32):
        self.cfg = cfg
        O, A, L = env.obs_size, env.action_size, cfg.latent_dim
        self.O, self.A, self.L, self.H = O, A, L, env.episode_length
        self.use_next_obs = use_next_obs(cfg, env)
        self.context_sizes = (O, A, 1) + ((O,) if self.use_next_obs else ())
        self.C = sum(self.context_sizes)
        self.N = cfg.context_batch
        self.belief_size, self.z_size, self.prev_context_size = 4 * L, 2 * L, self.C
        self.enc_g = GaussianEncoder(cfg.encoder_hidden, L, dtype=dtype)
        self.enc_l = GaussianEncoder(cfg.encoder_hidden, L, dtype=dtype)
        self.dec = MLP(cfg.decoder_hidden, self.C, dtype=dtype)
        self.club = ClubNet(cfg.club_hidden, L, dtype=dtype)

    def init(self, key) -> dict:
        ks = jax.random.split(key, 4)
        c = jnp.zeros((1, self.C))
        return {"enc_g": self.enc_g.init(ks[0], c), "enc_l": self.enc_l.init(ks[1], c),
                "dec": self.dec.init(ks[2], jnp.zeros((1, 2 * self.L))),
                "club": self.club.init(ks[3], jnp.zeros((1, self.L)))}

    def prev_context(self, obs, action, reward, next_obs):
        return context_vector(obs, action, reward, next_obs, self.use_next_obs)

    def _local_start(self, params, batch=()):
        """(mu, var) of z_l at an episode start: q_l(. | 0) (local_init=encoder_zero) or N(0, I) (normal)."""
        if self.cfg.local_init == "encoder_zero":
            return self.enc_l.apply(params["enc_l"], jnp.zeros(batch + (self.C,)))
        return jnp.zeros(batch + (self.L,)), jnp.ones(batch + (self.L,))

    # ------------------------------------------------------------------ online, in a pi_e meta-episode
    def online_init(self, params):
        z = jnp.zeros((self.L,))
        return dict(prec=z, mu_prec=z, n=jnp.zeros((), jnp.int32), mu_l=z, var_l=jnp.ones((self.L,)))

    def online_reset(self, params, carry, obs):
        mu_l, var_l = self._local_start(params)
        return dict(carry, mu_l=mu_l, var_l=var_l)

    def online_push(self, params, carry, obs, action, reward, next_obs):
        c = self.prev_context(obs, action, reward, next_obs)
        mu, var = self.enc_g.apply(params["enc_g"], c)
        mu_l, var_l = self.enc_l.apply(params["enc_l"], c)
        return dict(prec=carry["prec"] + 1.0 / var, mu_prec=carry["mu_prec"] + mu / var, n=carry["n"] + 1,
                    mu_l=mu_l, var_l=var_l)

    def online_posterior(self, params, carry):
        """The global posterior of the meta-episode's transitions so far; N(0, I) before the first."""
        empty = carry["n"] == 0
        var = 1.0 / jnp.where(empty, 1.0, carry["prec"])
        return jnp.where(empty, 0.0, var * carry["mu_prec"]), var

    def online_belief(self, params, carry):
        return jnp.concatenate([*self.online_posterior(params, carry), carry["mu_l"], carry["var_l"]])

    # ------------------------------------------------------------------ in a pi episode
    def pi_start(self, params, key, mu, var):
        k_g, k_l = jax.random.split(key)
        mu_l, var_l = self._local_start(params)
        return (mu + jnp.sqrt(var) * jax.random.normal(k_g, mu.shape),
                mu_l + jnp.sqrt(var_l) * jax.random.normal(k_l, mu_l.shape))

    def pi_latent(self, carry):
        return jnp.concatenate(carry)

    def pi_push(self, params, key, carry, obs, action, reward, next_obs):
        mu_l, var_l = self.enc_l.apply(params["enc_l"], self.prev_context(obs, action, reward, next_obs))
        return carry[0], mu_l + jnp.sqrt(var_l) * jax.random.normal(key, mu_l.shape)

    # ------------------------------------------------------------------ from a stored context
    def context_posterior(self, params, paths):
        """The global posterior of the first N stored rows (leaves [K, ...])."""
        c = transition_context(jax.tree.map(lambda x: x[: self.N], paths), self.use_next_obs)
        _, _, mu, var = prefix_posteriors(*self.enc_g.apply(params["enc_g"], c))
        return mu[-1], var[-1]

    # ------------------------------------------------------------------ training
    def noise(self, key, M: int, N: int):
        ks = jax.random.split(key, 5)
        L = self.L
        return dict(eps_g=jax.random.normal(ks[0], (M, L)), eps_rows=jax.random.normal(ks[1], (M, N, L)),
                    eps_l=jax.random.normal(ks[2], (M, N, L)), eps_rl=jax.random.normal(ks[3], (M, N, L)),
                    eps_rl_next=jax.random.normal(ks[4], (M, N, L)))

    def encode(self, params, batch):
        """The context rows' factors, prefix posteriors, the full posterior and its z_g sample [M, L], and the
        rows' local posteriors q_l(. | c_j) with samples, and q_l(. | c_{j-1})."""
        cb, eps = batch.ctx, batch.noise
        c = transition_context(cb, self.use_next_obs)
        mu_n, var_n = self.enc_g.apply(params["enc_g"], c)
        pre_mu, pre_var, post_mu, post_var = prefix_posteriors(mu_n, var_n)
        mu_g, var_g = post_mu[:, -1], post_var[:, -1]
        mu_l, var_l = self.enc_l.apply(params["enc_l"], c)
        mu_p, var_p = self.enc_l.apply(params["enc_l"], cb.prev_context)
        return dict(pre_mu=pre_mu, pre_var=pre_var, post_mu=post_mu, post_var=post_var, mu_g=mu_g, var_g=var_g,
                    z_g=mu_g + jnp.sqrt(var_g) * eps["eps_g"], mu_l=mu_l, var_l=var_l,
                    z_l=mu_l + jnp.sqrt(var_l) * eps["eps_l"], mu_prev=mu_p, var_prev=var_p)

    def _held_local(self, params, prev_context, is_first, mu_prev=None, var_prev=None):
        """The local part of the belief held at a row: q_l(. | c_{t-1}), or N(0, I) at an episode start under
        local_init=normal."""
        if mu_prev is None:
            mu_prev, var_prev = self.enc_l.apply(params["enc_l"], prev_context)
        if self.cfg.local_init == "normal":
            first = is_first[..., None] > 0
            mu_prev, var_prev = jnp.where(first, 0.0, mu_prev), jnp.where(first, 1.0, var_prev)
        return mu_prev, var_prev

    def club_loss(self, club_params, enc: dict):
        """Eq. 4 on stop-gradient (x = z_l of each context row, y = z_g of its task)."""
        M, N, L = enc["z_l"].shape
        x = jax.lax.stop_gradient(enc["z_l"]).reshape(M * N, L)
        y = jax.lax.stop_gradient(jnp.broadcast_to(enc["z_g"][:, None], (M, N, L))).reshape(M * N, L)
        return losses.club_nll(*self.club.apply(club_params, x), y)

    def pre_step(self, params, opt, batch, hyper, poisoned):
        """vCLUB's own Adam step (SPEC section 2, step 1), before the encoder loss uses it."""
        enc = self.encode(params, batch)
        loss, g = jax.value_and_grad(lambda gp: self.club_loss(gp, enc) + poisoned["club"])(params["club"])
        club, club_opt = adam_step(params["club"], g, opt["club"], hyper.lr_mi)
        return dict(params, club=club), dict(opt, club=club_opt), {"club": loss}

    def encoder_loss(self, params, batch, hyper, poisoned):
        """GLOBEX's encoder loss over the context rows (g held fixed) and the rows' views for the SAC losses.

        Returns (c_trans L_transition + beta_g KL_g + beta_l / N KL_l + c_mi L_MI, the terms, views):
        views["belief"] [M, N, 4L] = b_j; views["z"] = [z_g_j, z_l] and views["z_next"] = [z_g_j, z_l'] for RL
        row j, z_g_j ~ the global part of b_j (with gradient), z_l ~ q_l(. | c_{t-1}) and z_l' ~ q_l(. | c_t) of
        the RL row (stop-gradient).
        """
        cfg, cb, rb, eps = self.cfg, batch.ctx, batch.rl, batch.noise
        enc = self.encode(params, batch)
        M, N, L = enc["z_l"].shape
        terms = {}
        z_g_rows = jnp.broadcast_to(enc["z_g"][:, None], (M, N, L))
        recon = self.dec.apply(params["dec"], jnp.concatenate([z_g_rows, enc["z_l"]], -1))
        target = jnp.concatenate([cb.obs, cb.action, hyper.reward_scale * cb.reward[..., None]]
                                 + ([cb.next_obs] if self.use_next_obs else []), -1)
        terms["transition"] = losses.transition_loss(recon, target, self.context_sizes) + poisoned["transition"]
        terms["kl_g"] = losses.kl_global(enc["mu_g"], enc["var_g"]) + poisoned["kl_g"]
        if cfg.local_prior == "previous":
            mu_p, var_p = enc["mu_prev"], enc["var_prev"]
        else:
            mu_p, var_p = jnp.zeros_like(enc["mu_l"]), jnp.ones_like(enc["var_l"])
        terms["kl_l"] = losses.kl_local(enc["mu_l"], enc["var_l"], mu_p, var_p) + poisoned["kl_l"]
        g_mu, g_logvar = self.club.apply(jax.lax.stop_gradient(params["club"]), enc["z_l"])
        terms["mi"] = losses.mi_upper_bound(g_mu, g_logvar, enc["z_g"], cfg.mi_negatives) + poisoned["mi"]
        total = (hyper.c_trans * terms["transition"] + hyper.beta_g * terms["kl_g"]
                 + (hyper.beta_l / cfg.context_batch) * terms["kl_l"] + hyper.c_mi * terms["mi"])

        held_mu, held_var = self._held_local(params, cb.prev_context, cb.is_first, enc["mu_prev"], enc["var_prev"])
        belief = jnp.concatenate([enc["pre_mu"], enc["pre_var"], held_mu, held_var], -1)
        z_g = enc["pre_mu"] + jnp.sqrt(enc["pre_var"]) * eps["eps_rows"]
        sg = jax.lax.stop_gradient
        mu_rl, var_rl = self._held_local(params, rb.prev_context, rb.is_first)
        mu_nx, var_nx = self.enc_l.apply(params["enc_l"], transition_context(rb, self.use_next_obs))
        z_l = sg(mu_rl + jnp.sqrt(var_rl) * eps["eps_rl"])
        z_l_next = sg(mu_nx + jnp.sqrt(var_nx) * eps["eps_rl_next"])
        views = dict(belief=belief, z=jnp.concatenate([z_g, z_l], -1), z_next=jnp.concatenate([z_g, z_l_next], -1))
        return total, terms, views

    def post_beliefs(self, params, batch):
        """b'_j [M, N, 4L]: the global posterior of c_0..c_j and q_l(. | c_j)."""
        c = transition_context(batch.ctx, self.use_next_obs)
        _, _, post_mu, post_var = prefix_posteriors(*self.enc_g.apply(params["enc_g"], c))
        mu_l, var_l = self.enc_l.apply(params["enc_l"], c)
        return jnp.concatenate([post_mu, post_var, mu_l, var_l], -1)
