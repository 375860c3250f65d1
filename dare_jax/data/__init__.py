"""The demonstration corpus: sharded episode storage and the training-sample reader."""

from dare_jax.data.corpus import (
    FORMAT_VERSION,
    CorpusReader,
    CorpusWriter,
    action_offsets,
    corpus_info,
    decode_actions,
    encode_actions,
    episode_range,
    is_val_episode,
    merge_corpora,
    node_features,
    offsets_to_actions,
    synthetic_episode,
)

__all__ = [
    "FORMAT_VERSION",
    "CorpusReader",
    "CorpusWriter",
    "action_offsets",
    "corpus_info",
    "decode_actions",
    "encode_actions",
    "episode_range",
    "is_val_episode",
    "merge_corpora",
    "node_features",
    "offsets_to_actions",
    "synthetic_episode",
]
