"""Caption tokenizers: a pure-Python stand-in for pycocoevalcap's PTB step, and TOD3Cap's split.

pycocoevalcap tokenizes every caption with the Stanford CoreNLP 3.4.1 ``PTBTokenizer``
(``-preserveLines -lowerCase``, a Java subprocess writing a temporary file into the
installed package) and then drops the tokens in :data:`PTB_PUNCTUATIONS`.
:func:`ptb_tokenize` reproduces that result in Python for the captions a driving
captioner writes (words, decimals, thousands separators, ordinals, contractions,
hyphenated and slashed compounds, brackets, quotes, units and symbols); the test suite
compares it with the jar on such captions.

Known differences with the jar (none occurs in TOD3Cap-style captions):

* abbreviations: only letter-dot sequences (``e.g.``, ``u.s.``) and a short list of
  titles (``mr.``, ``dr.``, ``st.``, ...) keep their period; the jar knows many more;
* a period that ends an abbreviation at the very end of a caption stays attached
  (the jar adds a separate ``.`` that is then dropped anyway);
* non-ASCII punctuation is split off as a single-character token and not normalised
  (the jar maps e.g. curly quotes to `````/``''`` and then drops them);
* URLs, e-mail addresses, emoticons (``:]``), ``@name``, ``#12`` and SGML tags are split at
  punctuation, and a number's trailing period before other punctuation (``131.:``) is
  split off; the jar keeps these together.

:func:`tod3cap_tokenize` is what TOD3Cap's released evaluation does instead: split on
whitespace and drop the standalone tokens ``","`` and ``"."`` (no lower-casing).
"""

from __future__ import annotations

import re
from collections.abc import Iterable

PTB_PUNCTUATIONS: frozenset[str] = frozenset(
    ["''", "'", "``", "`", "-LRB-", "-RRB-", "-LCB-", "-RCB-",
     ".", "?", "!", ",", ":", "-", "--", "...", ";"]
)
"""Tokens that pycocoevalcap removes after the PTB tokenizer (case-sensitive, as there).

Under ``-lowerCase`` the jar writes brackets as ``-lrb-`` ... , which this upper-case list
does not remove: brackets stay in pycocoevalcap's tokens, and in :func:`ptb_tokenize`'s.
"""

_BRACKETS = {"(": "-lrb-", ")": "-rrb-", "[": "-lsb-", "]": "-rsb-", "{": "-lcb-", "}": "-rcb-"}
_ABBREVIATIONS = frozenset(
    ["mr.", "mrs.", "ms.", "dr.", "st.", "jr.", "sr.", "prof.", "mt.", "ft.", "vs.", "etc.",
     "inc.", "ltd.", "co.", "corp.", "no.", "ave.", "rd.", "blvd.", "approx."]
)
# Words the PTB lexer splits into two tokens.
_SPLIT_WORDS = {"cannot": ("can", "not"), "gonna": ("gon", "na"), "gotta": ("got", "ta"),
                "wanna": ("wan", "na"), "lemme": ("lem", "me"), "gimme": ("gim", "me")}

_TOKEN = re.compile(
    r"""
    (?P<abbr>(?:[a-z]\.){2,})                          # e.g. u.s.
  | (?P<number>(?:(?<![^\W_])[+-])?\d+(?:[.,:]\d+)+)      # 10.5  1,000  12:30
  | (?P<decimal>(?<![^\W_])\.\d+)                          # .25
  | (?P<signed>(?<![^\W_])[+-]\d+(?![^\W_]))             # +12
  | (?P<hashtag>\#[^\W_]+)
  | (?P<em>(?<![^\W_])'em(?![^\W_]))
  | (?P<word>[^\W_]+(?:[-/'&][^\W_]+)*)              # car  left-front  m/s  3rd
  | (?P<ellipsis>\.\.\.+)
  | (?P<dashes>--+)
  | (?P<quote2>``|''|")
  | (?P<other>\S)
    """,
    re.VERBOSE,
)
_CONTRACTION = re.compile(r"^(.+?)(n't|'s|'re|'ve|'ll|'d|'m)$")


def _split_word(word: str) -> list[str]:
    """Split contractions and the PTB's special words off one lower-cased word token."""
    if word in _SPLIT_WORDS:
        return list(_SPLIT_WORDS[word])
    if "'" not in word:
        return [word]
    if word == "y'all":
        return ["y'", "all"]
    if "'n'" in word:
        head, _, tail = word.partition("'n'")
        return [*_split_word(head), "'n'", *_split_word(tail)]
    match = _CONTRACTION.match(word)
    if match is None or "'" in match.group(1):
        return [word]  # o'clock, o'brien, ma'am: one word for the lexer
    stem, suffix = match.groups()
    return [*_split_word(stem), suffix]  # can't -> ca n't, it's -> it 's


def _ptb_tokens(text: str) -> list[str]:
    tokens: list[str] = []
    for match in _TOKEN.finditer(text.lower()):
        kind, value = match.lastgroup, match.group()
        if kind == "word":
            tokens.extend(_split_word(value))
        elif kind == "other" and value in _BRACKETS:
            tokens.append(_BRACKETS[value])
        elif kind == "dashes":
            tokens.append("--")
        elif kind == "ellipsis":
            tokens.append("...")
        elif kind == "quote2":
            tokens.append("''")  # the jar writes `` or '', both dropped afterwards
        else:
            tokens.append(value)
    return _attach_abbreviation_periods(tokens)


def _attach_abbreviation_periods(tokens: list[str]) -> list[str]:
    out: list[str] = []
    for token in tokens:
        if token == "." and out and f"{out[-1]}." in _ABBREVIATIONS:
            out[-1] = f"{out[-1]}."
        else:
            out.append(token)
    return out


def ptb_tokenize(text: str) -> str:
    """Tokenize one caption like pycocoevalcap's PTB step (lower-case, punctuation removed).

    Args:
        text: the raw caption.

    Returns:
        The tokens joined by single spaces, as pycocoevalcap passes them to the scorers.

    Example:
        >>> ptb_tokenize("The car (a sedan) isn't moving, it's 10.5 m away.")
        "the car -lrb- a sedan -rrb- is n't moving it 's 10.5 m away"
    """
    tokens = _ptb_tokens(text.replace("\n", " "))
    return " ".join(t for t in tokens if t not in PTB_PUNCTUATIONS)


def tod3cap_tokenize(text: str) -> str:
    """Tokenize one caption as TOD3Cap's released evaluation does.

    Args:
        text: the raw caption.

    Returns:
        The whitespace tokens without the standalone ``","`` and ``"."``, joined by spaces.

    Example:
        >>> tod3cap_tokenize("A car , parked nearby .")
        'A car parked nearby'
    """
    return " ".join(t for t in text.split() if t not in (",", "."))


def tokenize_all(texts: Iterable[str], tokenizer: str = "ptb") -> list[str]:
    """Tokenize many captions, computing each distinct caption once.

    Args:
        texts: raw captions.
        tokenizer: ``"ptb"`` (:func:`ptb_tokenize`), ``"tod3cap"`` (:func:`tod3cap_tokenize`)
            or ``"none"`` (returned unchanged).

    Returns:
        The tokenized captions, in input order.

    Raises:
        MTAConfigError: if ``tokenizer`` is not one of the three names.
    """
    fn = _TOKENIZERS.get(tokenizer, None)
    if fn is None and tokenizer != "none":
        from mta_plugin.errors import MTAConfigError

        raise MTAConfigError(
            f"Expected `tokenizer` to be one of 'ptb', 'tod3cap', 'none', got {tokenizer!r}"
        )
    texts = list(texts)
    if fn is None:
        return texts
    cache: dict[str, str] = {}
    out = []
    for text in texts:
        tok = cache.get(text)
        if tok is None:
            tok = cache[text] = fn(text)
        out.append(tok)
    return out


_TOKENIZERS = {"ptb": ptb_tokenize, "tod3cap": tod3cap_tokenize}
