"""FeatureBank: the momentum update against a hand computation, the queue, the statistics,
and kernel identification."""

import torch
import torch.nn.functional as F

from nbf.model import FeatureBank, id_sums, kernel_identification, label_ids, sample_background


def _small_case():
    # 3 kernels, 2 orientations, D = 2; one 2 x 3 feature map per image, two images
    km = torch.tensor([[[0, 0, 1], [-1, 2, 2]], [[1, -1, -1], [0, 2, 1]]])
    om = torch.tensor([[[1, 1, 0], [-1, 1, 0]], [[0, -1, -1], [1, 1, 0]]])
    occ = torch.zeros_like(km, dtype=torch.bool)
    occ[0, 1, 2] = True  # kernel 2 / orientation 0 of image 0 is hidden: must not count
    feats = F.normalize(torch.arange(1.0, 1.0 + 2 * 2 * 6).reshape(2, 2, 2, 3).sin(), dim=1)
    return feats, km, om, occ


def test_update_equals_hand_computation():
    feats, km, om, occ = _small_case()
    bank = FeatureBank(3, 2, 2, queue_size=4, generator=torch.Generator().manual_seed(0))
    before = bank.features.clone()
    bank.update_from_labels(feats, label_ids(km, om, occ, 2))
    expect = before.clone()
    for k in range(3):
        for o in range(2):
            xs = [feats[b, :, i, j] for b in range(2) for i in range(2) for j in range(3)
                  if km[b, i, j] == k and om[b, i, j] == o and not occ[b, i, j]]
            if xs:
                mean = torch.stack(xs).mean(0)
                v = 0.9 * before[k, o] + 0.1 * mean
                expect[k, o] = v / v.norm()
    # (kernel 2, orientation 0) appears only occluded: unchanged
    assert torch.equal(bank.features[2, 0], before[2, 0])
    assert torch.allclose(bank.features, expect, atol=1e-6)  # float32 sums of 6 unit vectors


def test_id_sums_counts():
    feats, km, om, occ = _small_case()
    sums, counts = id_sums(feats, label_ids(km, om, occ, 2), 6)
    assert counts.tolist() == [[0, 2, 1, 0, 0, 1], [0, 1, 2, 0, 0, 1]]
    assert torch.allclose(sums[1, 2], feats[1, :, 0, 0] + feats[1, :, 1, 2], atol=1e-6)


def test_queue_wraps_in_order():
    bank = FeatureBank(2, 1, 2, queue_size=3)
    x = F.normalize(torch.tensor([[1.0, 0], [0, 1], [1, 1], [-1, 0], [5, 5]]), dim=1)
    bank.enqueue(x[:2], torch.tensor([True, True]))
    bank.enqueue(x[2:], torch.tensor([True, True, False]))
    # slots 0, 1 then 2, 0 (wrapped); the invalid sample is dropped
    assert torch.allclose(bank.background, torch.stack([x[3], x[1], x[2]]))
    assert int(bank.queue_ptr) == 1
    assert torch.allclose(bank.background_feature(), F.normalize(bank.background.mean(0), dim=0))


def test_queue_keeps_the_last_valid_samples_when_more_come_than_it_holds():
    bank = FeatureBank(2, 1, 2, queue_size=3)
    x = F.normalize(torch.tensor([[1.0, 0], [0, 1], [1, 1], [-1, 0], [1, -1], [-1, -1]]), dim=1)
    before = bank.background.clone()
    bank.enqueue(x, torch.zeros(6, dtype=torch.bool))  # nothing valid: nothing moves
    assert torch.equal(bank.background, before) and int(bank.queue_ptr) == 0
    bank.enqueue(x[:1], torch.tensor([True]))  # slot 0, the pointer at 1
    # five valid of six (x[2] invalid) into three slots: the last three valid, x[3], x[4], x[5],
    # in order from slot 1 (wrapping to 0), the pointer moved by three
    bank.enqueue(x, torch.tensor([True, True, False, True, True, True]))
    assert torch.allclose(bank.background, torch.stack([x[5], x[3], x[4]]))
    assert int(bank.queue_ptr) == 1


def test_update_takes_soft_counts_and_the_batch_sums_as_the_labels_do():
    bank = FeatureBank(2, 1, 2, queue_size=4, generator=torch.Generator().manual_seed(2))
    before = bank.features.clone()
    # a soft count of 0.5: the mean is the sum over 0.5
    bank.update(torch.tensor([[0.2, 0.1], [0.0, 0.0]]), torch.tensor([0.5, 0.0]))
    v = 0.9 * before[0, 0] + 0.1 * torch.tensor([0.4, 0.2])
    assert torch.allclose(bank.features[0, 0], v / v.norm(), atol=1e-6)  # float32, 2 terms
    assert torch.equal(bank.features[1], before[1])
    # update_from_sums on per-image sums is update_from_labels on the maps
    feats, km, om, occ = _small_case()
    ids = label_ids(km, om, occ, 2)
    a = FeatureBank(3, 2, 2, queue_size=4, generator=torch.Generator().manual_seed(0))
    b = FeatureBank(3, 2, 2, queue_size=4, generator=torch.Generator().manual_seed(0))
    a.update_from_labels(feats, ids)
    b.update_from_sums(*id_sums(feats, ids, 6))
    assert torch.equal(a.features, b.features)


def test_update_keeps_unseen_rows_bitwise():
    bank = FeatureBank(3, 1, 2, queue_size=4, generator=torch.Generator().manual_seed(1))
    before = bank.features.clone()
    sums = torch.tensor([[0.0, 0.0], [3.0, 1.0], [0.0, 0.0]])
    bank.update(sums, torch.tensor([0.0, 2.0, 0.0]))
    assert torch.equal(bank.features[0], before[0]) and torch.equal(bank.features[2], before[2])
    v = 0.9 * before[1, 0] + 0.1 * torch.tensor([1.5, 0.5])
    assert torch.allclose(bank.features[1, 0], v / v.norm(), atol=1e-6)  # float32, 2 terms


def test_background_samples_are_off_body():
    feats, km, _, _ = _small_case()
    x, ok = sample_background(feats, km, 3, torch.Generator().manual_seed(0))
    assert ok.tolist() == [True, False, False, True, True, False]  # 1 and 2 background pixels
    bg = {tuple(feats[b, :, i, j].tolist()) for b in range(2) for i in range(2) for j in range(3)
          if km[b, i, j] < 0}
    assert all(tuple(v.tolist()) in bg for v in x[ok])


def test_kernel_identification():
    N, O, D = 4, 2, 8
    rows = F.normalize(torch.randn(N, O, D, generator=torch.Generator().manual_seed(1)), dim=-1)
    adj = torch.zeros(N, N, dtype=torch.bool)
    adj[0, 1] = adj[1, 0] = True
    km = torch.tensor([[[0, 1, 2, 3]]])
    om = torch.tensor([[[1, 0, 1, 0]]])
    occ = torch.zeros_like(km, dtype=torch.bool)
    # pixel features: exact rows, except pixel 0 shows kernel 1 (a 1-ring neighbour of 0)
    # and pixel 2 shows kernel 2 in the other orientation
    f = torch.stack([rows[1, 0], rows[1, 0], rows[2, 0], rows[3, 0]], dim=1)[None, :, None]
    acc = kernel_identification(f, km, om, occ, rows, adj)
    assert acc["pixels"] == 4
    assert acc["top1"] == 0.5 and acc["top1_kernel"] == 0.75 and acc["ring1"] == 1.0
