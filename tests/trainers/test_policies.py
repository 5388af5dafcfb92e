"""trainers.policies: the one policy interface, scripted replay, and the VLM policy's per-turn cap."""

import math

import pytest
import torch
from PIL import Image

from trainers.policies import Policy, PolicyError, PolicyInput, ScriptedPolicy, VLMPolicy, generate_turns

SYSTEM = [{"type": "text", "text": "Reply with one action tag."}]


def _obs(n_images=2, text="Turn 1 of 3 (3 left)."):
    content = [{"type": "text", "text": text}] + [{"type": "image"} for _ in range(n_images)]
    msgs = [{"role": "system", "content": SYSTEM}, {"role": "user", "content": content}]
    return PolicyInput(msgs, [Image.new("RGB", (56, 56), (40 * i, 90, 200)) for i in range(n_images)])


def test_scripted_policy_replays_then_falls_back():
    pol = ScriptedPolicy(['<update_pose>{"rotate":{"z":5.00,"order":"ZXY"}}</update_pose>'])
    assert isinstance(pol, Policy)
    pol.reset(0)
    assert pol.act(_obs()).startswith("<update_pose>") and pol.act(_obs()) == "<stop>{}</stop>"
    pol.reset(1)
    assert pol.act_batch([_obs()]) == ['<update_pose>{"rotate":{"z":5.00,"order":"ZXY"}}</update_pose>']


@pytest.fixture(scope="module")
def tiny(tiny_vlm_dir):
    from trainers.models import load_model, load_processor

    model = load_model(str(tiny_vlm_dir))
    model.eval()
    return model, load_processor(str(tiny_vlm_dir))


def test_vlm_policy_caps_each_turn_and_records_sampler_logprobs(tiny):
    model, processor = tiny
    pol = VLMPolicy(model, processor, do_sample=True, temperature=0.7, max_new_tokens=6, seed=3)
    pol.reset(3)
    gens = pol.generate([_obs(2), _obs(1, "Turn 2 of 3 (2 left).")])
    assert len(gens) == 2
    for g in gens:
        assert len(g.logprobs) == len(g.token_ids) and 1 <= len(g.token_ids) <= 6
        assert len(g.token_ids) == 6 or g.finished  # only an EOS ends a turn before the cap
        assert all(lp <= 0 and math.isfinite(lp) for lp in g.logprobs)
        assert g.finished == (g.token_ids[-1] == processor.tokenizer.eos_token_id)
        assert model.config.image_token_id not in g.token_ids  # never samples an image placeholder
    # same seed, same samples; greedy is deterministic
    pol.reset(3)
    assert [g.token_ids for g in pol.generate([_obs(2), _obs(1, "Turn 2 of 3 (2 left).")])] == [g.token_ids for g in gens]
    greedy = VLMPolicy(model, processor, do_sample=False, max_new_tokens=5)
    assert greedy.act(_obs()) == greedy.act(_obs())


def test_sampler_logprobs_match_the_tempered_model_distribution(tiny):
    model, processor = tiny
    pol = VLMPolicy(model, processor, do_sample=True, temperature=0.7, max_new_tokens=4)
    pol.reset(0)
    obs = _obs(1)
    ctx = pol.context_ids(obs.messages, obs.images)
    g = generate_turns(model, processor, [ctx], [obs.images], 4, temperature=0.7)[0]
    full = torch.tensor([ctx + g.token_ids])
    batch = processor.image_processor(images=obs.images, return_tensors="pt")
    with torch.no_grad():
        logits = model(input_ids=full, pixel_values=batch["pixel_values"], image_grid_thw=batch["image_grid_thw"],
                       mm_token_type_ids=(full == model.config.image_token_id).long()).logits[0]
    logp = torch.log_softmax(logits[len(ctx) - 1:-1] / 0.7, -1)
    ref = logp[torch.arange(len(g.token_ids)), torch.tensor(g.token_ids)]
    assert torch.allclose(ref, torch.tensor(g.logprobs), atol=2e-2)


def test_mismatched_images_are_a_clear_error(tiny):
    model, processor = tiny
    pol = VLMPolicy(model, processor, max_new_tokens=2)
    obs = _obs(2)
    ctx = pol.context_ids(obs.messages, obs.images)
    with pytest.raises(PolicyError, match="image"):
        generate_turns(model, processor, [ctx], [obs.images[:1]], 2)
    with pytest.raises(PolicyError):
        VLMPolicy(model, processor, max_new_tokens=0)
