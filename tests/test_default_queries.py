"""The default evaluation queries: paraphrases make the headline, labels and parts are reported apart."""

from opennerf_core.evaluation import default_queries
from opennerf_core.types import SceneLabels
from ros2_opennerf.reporting import mean_rows


def labels(**aliases) -> SceneLabels:
    return SceneLabels(objects={1: "mug", 2: "bowl", 3: "toy car"}, parts={101: ("wheel", 3), 102: ("wheel", 3)},
                       aliases={int(k[1:]): v for k, v in aliases.items()})


def test_paraphrases_first_then_labels_then_parts():
    qs = default_queries(labels(i1=["coffee cup", "a striped cup"], i2=["blue bowl"], i101=["tyre"]))
    kinds = [(q.kind, q.text, q.gt_ids) for q in qs]
    assert kinds == [("paraphrase", "coffee cup", [1]), ("paraphrase", "a striped cup", [1]),
                     ("paraphrase", "blue bowl", [2]), ("label", "mug", [1]), ("label", "bowl", [2]),
                     ("label", "toy car", [3]), ("part", "wheel", [101, 102]), ("part", "tyre", [101, 102])]


def test_a_phrase_two_objects_share_has_no_single_answer():
    qs = default_queries(labels(i1=["dish"], i2=["Dish", "blue bowl"]), parts=False)
    assert [q.text for q in qs if q.kind == "paraphrase"] == ["blue bowl"]
    qs = default_queries(labels(i1=["bowl"]), parts=False)  # the mug's alias is the bowl's label
    assert [q.text for q in qs] == ["mug", "toy car"]


def test_without_aliases_the_headline_is_the_labels():
    qs = default_queries(labels(), parts=False)
    assert {q.kind for q in qs} == {"label"}
    one = {"auprc": 0.5, "fpr95": 0.1, "auroc": 0.9}
    nan = {"auprc": float("nan"), "fpr95": float("nan"), "auroc": float("nan")}
    rows = mean_rows({"mean": one, "mean_of": "label", "mean_labels": one, "mean_parts": nan})
    assert [name for name, _ in rows] == ["mean: object labels"]
    rows = mean_rows({"mean": one, "mean_of": "paraphrase", "mean_labels": one, "mean_parts": one})
    assert [name for name, _ in rows] == ["mean: object paraphrases", "mean: object labels", "mean: parts"]
