"""Detection: boxes of the named object and of the agent with Grounding DINO (transformers).

The object phrase comes from the clip's prompt (`object_phrase`: the noun phrase after the first
article, "pick up the red box" -> "red box") unless the config fixes one. Boxes are
(x0, y0, x1, y1) in pixels of the frame.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
import torch

ARTICLES = {"the", "a", "an", "some"}
# Words that end the object's noun phrase: prepositions, conjunctions, adverbs of place.
STOP_WORDS = {"to", "into", "onto", "on", "in", "inside", "from", "with", "along", "across", "over", "under", "off",
              "and", "then", "at", "by", "towards", "toward", "through", "up", "down", "left", "right", "back", "out",
              "away", "around", "near", "next", "so", "until", "while", "using", "of", "for", "is", "which", "that"}


# Phrases naming the agent, not the object ("the person picks up a cup").
AGENT_WORDS = {"person", "people", "user", "human", "man", "woman", "someone", "hand", "hands", "robot", "gripper",
               "arm", "arms", "operator"}


def object_phrase(prompt: str, *, max_words: int = 4) -> str:
    """The manipulated object's noun phrase in a task prompt: the first phrase after an article that does
    not name the agent, up to a preposition or conjunction; the whole prompt when there is none."""
    words = re.findall(r"[a-z0-9'-]+", prompt.lower())
    for i, word in enumerate(words):
        if word in ARTICLES:
            phrase = []
            for w in words[i + 1:]:
                if w in STOP_WORDS or w in ARTICLES or len(phrase) == max_words:
                    break
                phrase.append(w)
            if phrase and not AGENT_WORDS & set(phrase):
                return " ".join(phrase)
    return " ".join(words) or prompt


def grounding_text(phrases: str) -> str:
    """Grounding DINO's text format: lower case, each phrase ending with a period."""
    parts = [p.strip() for p in phrases.lower().split(".") if p.strip()]
    return " ".join(f"{p}." for p in parts)


@dataclass
class Detection:
    box: np.ndarray  # float [4] x0, y0, x1, y1 pixels
    score: float
    label: str


def iou(a: np.ndarray, b: np.ndarray) -> float:
    x0, y0 = max(a[0], b[0]), max(a[1], b[1])
    x1, y1 = min(a[2], b[2]), min(a[3], b[3])
    inter = max(0.0, x1 - x0) * max(0.0, y1 - y0)
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


class Detector:
    """Grounding DINO from a directory or hub id (`GroundingDinoForObjectDetection` and its processor)."""

    def __init__(self, path: str, *, device: torch.device, dtype: torch.dtype, box_threshold: float,
                 text_threshold: float):
        from transformers import AutoProcessor, GroundingDinoForObjectDetection

        self.processor = AutoProcessor.from_pretrained(path)
        self.model = GroundingDinoForObjectDetection.from_pretrained(path, dtype=dtype).to(device).eval()
        self.device, self.dtype = device, dtype
        self.box_threshold, self.text_threshold = box_threshold, text_threshold

    @torch.no_grad()
    def __call__(self, frame: np.ndarray, phrases: str, *, max_boxes: int = 1) -> list[Detection]:
        """Boxes for `phrases` in one RGB frame uint8 [H, W, 3], best first, after non-maximum suppression."""
        text = grounding_text(phrases)
        inputs = self.processor(images=frame, text=text, return_tensors="pt").to(self.device)
        inputs["pixel_values"] = inputs["pixel_values"].to(self.dtype)
        outputs = self.model(**inputs)
        result = self.processor.post_process_grounded_object_detection(
            outputs, inputs["input_ids"], threshold=self.box_threshold, text_threshold=self.text_threshold,
            target_sizes=[frame.shape[:2]])[0]
        order = torch.argsort(result["scores"], descending=True).tolist()
        height, width = frame.shape[:2]
        kept: list[Detection] = []
        for i in order:
            box = result["boxes"][i].float().cpu().numpy().clip([0, 0, 0, 0], [width, height, width, height])
            if box[2] - box[0] < 1 or box[3] - box[1] < 1 or any(iou(box, k.box) > 0.5 for k in kept):
                continue
            kept.append(Detection(box=box, score=float(result["scores"][i]), label=str(result["text_labels"][i])))
            if len(kept) == max_boxes:
                break
        return kept
