"""Word-level caption tokenizer for the reference stack's small language model.

The default LLM of the reference stack is a small ``LlamaForCausalLM`` built in code, so it
has no pretrained vocabulary. :func:`build_word_tokenizer` trains a word-level vocabulary on
the caption corpus with the ``tokenizers`` library (offline, deterministic) and wraps it as a
``transformers.PreTrainedTokenizerFast`` with ``<pad>``, ``<unk>``, ``<s>`` (bos) and ``</s>``
(eos). Text is NFKC-normalised and lower-cased (pycocoevalcap's PTB tokenizer lower-cases as
well); decimal numbers such as ``10.5`` and clitics such as ``'s`` stay single tokens, and
punctuation is its own token. Decoding joins words with spaces and removes the space before
punctuation (``clean_up_tokenization_spaces``).

For a real Llama checkpoint use :func:`load_tokenizer` on the checkpoint directory instead.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

from mta_plugin.errors import DataFormatError, MTAConfigError

PAD_TOKEN = "<pad>"
UNK_TOKEN = "<unk>"
BOS_TOKEN = "<s>"
EOS_TOKEN = "</s>"
SPECIAL_TOKENS: tuple[str, ...] = (PAD_TOKEN, UNK_TOKEN, BOS_TOKEN, EOS_TOKEN)
"""Special tokens in id order: pad = 0, unk = 1, bos = 2, eos = 3."""

# Decimal numbers, clitics ('s, 're), words, then any single punctuation mark.
_WORD_PATTERN = r"\d+(?:\.\d+)?|'[^\W\d]+|[^\W\d]+|[^\w\s]"


def build_word_tokenizer(captions: Iterable[str], save_dir: str | os.PathLike | None = None):
    """Train a word-level tokenizer on a caption corpus.

    Args:
        captions: the caption corpus (every word that occurs gets an id).
        save_dir: when given, the tokenizer is also saved there (``save_pretrained`` layout,
            written atomically) so that evaluation and export reuse the same vocabulary.

    Returns:
        A ``transformers.PreTrainedTokenizerFast`` with pad/unk/bos/eos ids 0/1/2/3.

    Raises:
        DataFormatError: if ``captions`` is empty or holds something that is not a string.

    Example:
        >>> tok = build_word_tokenizer(["A car is parked.", "A pedestrian's walking."])
        >>> ids = tok("a car is walking.", add_special_tokens=False).input_ids
        >>> tok.decode(ids)
        'a car is walking.'
    """
    from tokenizers import Regex, Tokenizer, models, normalizers, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    corpus = _check_corpus(captions)
    core = Tokenizer(models.WordLevel(unk_token=UNK_TOKEN))
    core.normalizer = normalizers.Sequence([normalizers.NFKC(), normalizers.Lowercase()])
    core.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.WhitespaceSplit(),
            pre_tokenizers.Split(Regex(_WORD_PATTERN), behavior="isolated"),
        ]
    )
    trainer = trainers.WordLevelTrainer(
        special_tokens=list(SPECIAL_TOKENS), min_frequency=1, show_progress=False
    )
    core.train_from_iterator(corpus, trainer)
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=core,
        pad_token=PAD_TOKEN,
        unk_token=UNK_TOKEN,
        bos_token=BOS_TOKEN,
        eos_token=EOS_TOKEN,
        clean_up_tokenization_spaces=True,
    )
    if save_dir is not None:
        save_tokenizer(tokenizer, save_dir)
    return tokenizer


def _check_corpus(captions: Iterable[str]) -> list[str]:
    if isinstance(captions, str):
        raise DataFormatError(
            "Expected `captions` to be an iterable of caption strings, got a single string"
        )
    corpus = list(captions)
    if not corpus:
        raise DataFormatError("Expected `captions` to hold at least one caption, got none")
    for i, caption in enumerate(corpus):
        if not isinstance(caption, str):
            raise DataFormatError(
                f"Expected `captions[{i}]` to be a str, got {type(caption).__name__}"
            )
    return corpus


def save_tokenizer(tokenizer, save_dir: str | os.PathLike) -> Path:
    """Save a tokenizer with ``save_pretrained``, atomically file by file.

    The files are first written to a temporary folder next to ``save_dir`` and then moved in
    one by one with :func:`mta_plugin._fileio.commit_file` (fsync, umask mode, ``os.replace``),
    so a crash never leaves a half-written ``tokenizer.json``.

    Args:
        tokenizer: any ``transformers`` tokenizer.
        save_dir: destination folder (created if missing).

    Returns:
        The destination folder.
    """
    from mta_plugin._fileio import commit_file, make_dirs, staging_dir

    target = make_dirs(save_dir)
    with staging_dir(target.parent, target.name) as staging:
        tokenizer.save_pretrained(staging)
        for item in staging.iterdir():
            commit_file(item, target / item.name)
    return target


def load_tokenizer(path: str | os.PathLike):
    """Load a tokenizer saved by :func:`build_word_tokenizer` or shipped with a Llama checkpoint.

    Args:
        path: a folder with ``tokenizer.json`` / ``tokenizer_config.json``.

    Returns:
        The tokenizer (``AutoTokenizer.from_pretrained``), with a pad token set to the eos
        token when the checkpoint defines none (Llama 3 does not).

    Raises:
        MTAConfigError: if ``path`` is not a folder.
    """
    from transformers import AutoTokenizer

    folder = Path(path)
    if not folder.is_dir():
        raise MTAConfigError(f"Expected `tokenizer` to be a tokenizer folder, got {str(path)!r}")
    tokenizer = AutoTokenizer.from_pretrained(str(folder))
    if tokenizer.pad_token_id is None:
        tokenizer.pad_token = tokenizer.eos_token
    return tokenizer
