"""The towers' probes: each number against an independent computation (NumPy's least squares on
the ridge's augmented system, a confusion matrix, brute-force ranking)."""

import numpy as np
import pytest
import torch

from hybriddepth.data.synthetic.stills import render_stills
from hybriddepth.eval import probes


def augmented_ridge(x: np.ndarray, y: np.ndarray, classes: int, ridge: float) -> np.ndarray:
    """Predictions of the ridge probe from ``lstsq`` of [Z; sqrt(n ridge) I] w = [Y - mean; 0],
    Z the standardised features (population mean, sample std) - the normal equations' solution
    without forming them."""
    mean, std = x.mean(0), np.maximum(x.std(0, ddof=1), 1e-6)
    z = (x - mean) / std
    target = np.eye(classes)[y]
    offset = target.mean(0)
    n, d = z.shape
    a = np.vstack([z, np.sqrt(n * ridge) * np.eye(d)])
    b = np.vstack([target - offset, np.zeros((d, classes))])
    weight = np.linalg.lstsq(a, b, rcond=None)[0]
    return weight, mean, std, offset


def iou_from_confusion(predicted: np.ndarray, true: np.ndarray, classes: int) -> float:
    confusion = np.zeros((classes, classes))
    np.add.at(confusion, (true, predicted), 1)
    inter = np.diag(confusion)
    union = confusion.sum(0) + confusion.sum(1) - inter
    return float((inter[union > 0] / union[union > 0]).mean())


def test_the_ridge_probe_is_the_least_squares_solution():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(300, 12)) * rng.uniform(0.1, 5, 12) + rng.normal(size=12)
    y = (x[:, :3] @ rng.normal(size=(3, 4))).argmax(1)
    model = probes.ridge_fit(torch.from_numpy(x), torch.from_numpy(y), 4, ridge=0.05)
    weight, mean, std, offset = augmented_ridge(x, y, 4, 0.05)
    np.testing.assert_allclose(model[2].numpy(), weight, rtol=1e-8, atol=1e-10)
    expected = (((x - mean) / std) @ weight + offset).argmax(1)
    np.testing.assert_array_equal(
        probes.ridge_predict(model, torch.from_numpy(x)).numpy(), expected
    )
    assert (expected == y).mean() > 0.8  # a separable problem is learned


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mean_iou_is_the_confusion_matrix_s(seed):
    rng = np.random.default_rng(seed)
    true = rng.integers(0, 5, 400)
    predicted = np.where(rng.random(400) < 0.6, true, rng.integers(0, 6, 400))
    assert probes.mean_iou(predicted, true, 6) == pytest.approx(
        iou_from_confusion(predicted, true, 6)
    )


def test_a_cell_takes_the_class_covering_most_of_it():
    rng = np.random.default_rng(3)
    labels = rng.integers(0, 4, (2, 32, 48)).astype(np.uint8)
    labels[0, :16, :16] = 2
    labels[0, 3, 3] = 1
    cells = probes.cell_labels(labels, 7)
    assert cells.shape == (2, 2, 3)
    for b in range(2):
        for i in range(2):
            for j in range(3):
                block = labels[b, 16 * i : 16 * i + 16, 16 * j : 16 * j + 16]
                counts = np.bincount(block.ravel(), minlength=7)
                assert cells[b, i, j] == counts.argmax()
    assert cells[0, 0, 0] == 2


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_retrieval_counts_a_caption_of_the_same_text_as_a_hit(seed):
    rng = np.random.default_rng(seed)
    captions = [str(c) for c in rng.integers(0, 12, 30)]  # several stills share a caption
    similarity = torch.from_numpy(rng.normal(size=(30, 30)))
    similarity += 1.5 * torch.eye(30)  # most rank their own caption high

    def brute(k):
        hits = 0
        for i, row in enumerate(similarity.tolist()):
            top = sorted(range(30), key=lambda j: -row[j])[:k]
            hits += any(captions[j] == captions[i] for j in top)
        return hits / 30

    for k in (1, 2, 5, 30):
        assert probes.retrieval_hits(similarity, captions, k) == pytest.approx(brute(k))
    assert probes.retrieval_hits(similarity, captions, 30) == 1.0


def test_the_segmentation_probe_scores_what_an_independent_fit_scores():
    stills = render_stills(5, 4, 2, 64, 32)
    fit, score = stills.subset(stills.scenes < 2), stills.subset(stills.scenes >= 2)
    torch.manual_seed(0)
    from hybriddepth.models.towers.world.build import feature_tower

    tower = feature_tower("dino").eval()
    found = probes.segmentation_probe(tower, fit, score)

    classes = 7

    def samples(part):
        with torch.no_grad():
            images = torch.from_numpy(part.images).permute(0, 3, 1, 2).float() / 255
            maps = tower(images)
        grid = torch.cat(
            [
                torch.nn.functional.interpolate(m, size=(2, 4), mode="bilinear", antialias=True)
                for m in maps
            ],
            1,
        )
        x = grid.permute(0, 2, 3, 1).reshape(-1, grid.shape[1]).double().numpy()
        blocks = part.labels.reshape(len(part), 2, 16, 4, 16).transpose(0, 1, 3, 2, 4)
        flat = blocks.reshape(len(part), 2, 4, 256)
        y = np.array([np.bincount(c, minlength=classes).argmax() for c in flat.reshape(-1, 256)])
        return x, y

    x_fit, y_fit = samples(fit)
    x_score, y_score = samples(score)
    weight, mean, std, offset = augmented_ridge(x_fit, y_fit, classes, probes.RIDGE)
    predicted = (((x_score - mean) / std) @ weight + offset).argmax(1)
    assert found == pytest.approx(iou_from_confusion(predicted, y_score, classes), abs=1e-9)
