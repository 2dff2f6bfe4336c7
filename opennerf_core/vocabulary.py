"""The open vocabulary a query must beat to be "found": the 80 COCO "thing" categories (Lin et al., ECCV 2014) and
the 91 COCO-Stuff "stuff" categories (Caesar et al., CVPR 2018; names without their "-other"/"-stuff" suffixes) - a
standard list of everyday things and surfaces, chosen independently of any scene here - and LERF's canonical
phrases.

An instance is the answer to a query only when the query describes its embedding better than (nearly) every one of
these names does (:func:`opennerf_core.query.vocabulary_rank_score`): a rank inside one embedding space, so the same
threshold holds for a sentence model and for CLIP, whose image-text cosines are small (the modality gap) but whose
rankings still name the right object.
"""

COCO_CATEGORIES = (
    "person", "bicycle", "car", "motorcycle", "airplane", "bus", "train", "truck", "boat", "traffic light",
    "fire hydrant", "stop sign", "parking meter", "bench", "bird", "cat", "dog", "horse", "sheep", "cow", "elephant",
    "bear", "zebra", "giraffe", "backpack", "umbrella", "handbag", "tie", "suitcase", "frisbee", "skis", "snowboard",
    "sports ball", "kite", "baseball bat", "baseball glove", "skateboard", "surfboard", "tennis racket", "bottle",
    "wine glass", "cup", "fork", "knife", "spoon", "bowl", "banana", "apple", "sandwich", "orange", "broccoli",
    "carrot", "hot dog", "pizza", "donut", "cake", "chair", "couch", "potted plant", "bed", "dining table", "toilet",
    "tv", "laptop", "mouse", "remote", "keyboard", "cell phone", "microwave", "oven", "toaster", "sink",
    "refrigerator", "book", "clock", "vase", "scissors", "teddy bear", "hair drier", "toothbrush",
)

COCO_STUFF_CATEGORIES = (
    "banner", "blanket", "branch", "bridge", "building", "bush", "cabinet", "cage", "cardboard", "carpet", "ceiling",
    "ceiling tile", "cloth", "clothes", "clouds", "counter", "cupboard", "curtain", "desk", "dirt", "door", "fence",
    "marble floor", "floor", "stone floor", "tile floor", "wood floor", "flower", "fog", "food", "fruit", "furniture",
    "grass", "gravel", "ground", "hill", "house", "leaves", "light", "mat", "metal", "mirror", "moss", "mountain",
    "mud", "napkin", "net", "paper", "pavement", "pillow", "plant", "plastic", "platform", "playingfield", "railing",
    "railroad", "river", "road", "rock", "roof", "rug", "salad", "sand", "sea", "shelf", "sky", "skyscraper", "snow",
    "solid", "stairs", "stone", "straw", "structural", "table", "tent", "textile", "towel", "tree", "vegetable",
    "brick wall", "concrete wall", "wall", "wall panel", "stone wall", "tile wall", "wood wall", "water", "waterdrops",
    "window blind", "window", "wood",
)

CANONICAL_PHRASES = ("object", "things", "stuff", "texture")
"""LERF's canonical negatives."""

FOUND_VOCABULARY = tuple(dict.fromkeys(COCO_CATEGORIES + COCO_STUFF_CATEGORIES + CANONICAL_PHRASES))
