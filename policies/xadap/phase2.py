"""xadap's phase 2 (RMA): the adaptation encoder regresses the phase-1 latent from the last `history`
observations on the student's own rollouts (the student acts with its own latent, refreshed every
`latent_every` steps as deployed: DAgger-style), everything else frozen. Writes DIR/phase2/adaptation.pt
(resumable; kept on SIGINT/SIGTERM) and TensorBoard logs (`adaptation/loss`, `adaptation/position_error`,
`perf/env_steps_per_s`); `training.train` runs it after phase 1 and writes DIR/xadap.pt.
"""

from __future__ import annotations

import time
from pathlib import Path

import torch

from diffquad.envs.task import QuadTask
from diffquad.evaluation import run_guard
from policies.xadap.step import task_spec
from policies.xadap.training import TrainConfig, load_phase1_actor, task_config


def _resume_phase2(state_file: Path, source: Path, policy, opt, resume: bool, log) -> int:
    """Load phase 2's saved encoder and optimiser when it regressed the latent of `source` (the phase-1
    checkpoint in use); returns the step to start at (0: afresh)."""
    if not (resume and state_file.is_file()):
        return 0
    try:
        st = torch.load(state_file, map_location="cpu", weights_only=True)
        st["step"], st["adaptation"], st["optimizer"]  # the keys a resume needs (KeyError otherwise)
    except Exception as e:  # noqa: BLE001 - an unreadable state: start phase 2 afresh
        log(f"warning: cannot read {state_file} ({type(e).__name__}); phase 2 starts afresh")
        return 0
    if st.get("phase1_checkpoint") != source.name:  # phase 1 went on since: that encoder regressed another latent
        log(f"phase 2: {state_file.name} was trained on the latent of "
            f"{st.get('phase1_checkpoint') or 'an unrecorded phase-1 checkpoint'}, phase 1 is now at "
            f"{source.name}: phase 2 starts afresh")
        return 0
    policy.adaptation.load_state_dict(st["adaptation"])
    opt.load_state_dict(st["optimizer"])
    log(f"phase 2: resumed at step {int(st['step'])}")
    return int(st["step"])


def _adaptation_step(cfg: TrainConfig, task: QuadTask, actor, policy, opt, step: int, z_all):
    """One phase-2 step: regress the phase-1 latent on a sub-batch, then the student acts with its own latent
    (refreshed every `latent_every` steps, as the deployed controller does). Returns (loss, latent in use)."""
    obs = task.observations()
    B, H = task.num_envs, cfg.history
    hist = obs["history"].view(B, H, -1)
    with torch.no_grad():
        target = actor.priv_latent(obs)
        if z_all is None or step % cfg.latent_every == 0:
            z_all = policy.latent(hist)
    sub = torch.randperm(B)[: cfg.adaptation_batch]
    loss = torch.nn.functional.mse_loss(policy.latent(hist[sub]), target[sub])
    opt.zero_grad()
    loss.backward()
    opt.step()
    with torch.no_grad():  # DAgger-style: the student's own rollouts
        task.step(policy.output(obs["policy"], z_all))
    return float(loss.detach()), z_all


def _student(actor, cfg: TrainConfig):
    """The deployable policy of the phase-1 actor with only its adaptation encoder trainable, and its optimiser."""
    policy = actor.to_policy(cfg.history, cfg.adaptation_channels)
    policy.requires_grad_(False)
    policy.adaptation.requires_grad_(True)
    return policy, torch.optim.Adam(policy.adaptation.parameters(), lr=cfg.adaptation_lr)


def train_phase2(cfg: TrainConfig, out: Path, resume: bool = False, log=print):
    """Adaptation module by latent regression; returns (policy, stats)."""
    from torch.utils.tensorboard import SummaryWriter

    actor, source = load_phase1_actor(cfg, out)
    policy, opt = _student(actor, cfg)
    folder = out / "phase2"
    folder.mkdir(parents=True, exist_ok=True)
    state_file = folder / "adaptation.pt"
    start = _resume_phase2(state_file, source, policy, opt, resume, log)
    torch.manual_seed(cfg.seed + 7)
    task = QuadTask(task_config(cfg, cfg.adaptation_envs, cfg.history, seed_offset=start + 1000),
                    task_spec(cfg.outer_loop(), cfg.commands()))
    writer = SummaryWriter(str(folder), flush_secs=10)
    t0, loss_avg, z_all, n = time.time(), None, None, cfg.adaptation_steps

    def save_state(done: int) -> None:
        run_guard.atomic_torch_save({"adaptation": policy.adaptation.state_dict(), "optimizer": opt.state_dict(),
                                     "step": done, "phase1_checkpoint": source.name}, state_file)

    with run_guard.deferred():  # a signal ends the step in flight, then saves the state
        for step in range(start, n):
            lv, z_all = _adaptation_step(cfg, task, actor, policy, opt, step, z_all)
            if step % 50 == 0 or step == n - 1:
                loss_avg = lv if loss_avg is None else 0.8 * loss_avg + 0.2 * lv
                pos = float(task.last_errors["position_error"].nan_to_num(0.0).mean())
                rate = (step + 1 - start) * task.num_envs / max(time.time() - t0, 1e-9)
                for k, v in (("adaptation/loss", lv), ("adaptation/position_error", pos),
                             ("perf/env_steps_per_s", rate)):
                    writer.add_scalar(k, v, step)
                log(f"phase 2: step {step + 1}/{n}  latent MSE {lv:.4f}  position error {pos:.3f} m"
                    f"  {rate:,.0f} env-steps/s")
            if (step + 1) % 500 == 0 or step == n - 1 or run_guard.requested() is not None:
                save_state(step + 1)
            if run_guard.requested() is not None:
                writer.close()
                raise run_guard.Interrupted(f"phase 2 saved {state_file} (step {step + 1} of {n}); "
                                            "continue with --resume")
    writer.close()
    wall, steps = time.time() - t0, (n - start) * task.num_envs
    policy.eval()
    policy.requires_grad_(False)
    return policy, {"steps": n - start, "env_steps": steps, "wall_s": round(wall, 1),
                    "env_steps_per_s": round(steps / wall, 1) if wall > 0 else None, "num_envs": task.num_envs,
                    "final_latent_mse": loss_avg, "phase1_checkpoint": source.name}


__all__ = ["train_phase2"]
