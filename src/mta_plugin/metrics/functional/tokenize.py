"""Caption tokenizers: a pure-Python stand-in for pycocoevalcap's PTB step, and TOD3Cap's split.

pycocoevalcap tokenizes every caption with the Stanford CoreNLP 3.4.1 ``PTBTokenizer``
(``-preserveLines -lowerCase``, a Java subprocess writing a temporary file into the
installed package) and then drops the tokens in :data:`PTB_PUNCTUATIONS`.
:func:`ptb_tokenize` reproduces that result in Python for the captions a driving
captioner writes (words, decimals, thousands separators, ordinals, contractions,
hyphenated and slashed compounds, brackets, quotes, units and symbols); the test suite
compares it with the jar on such captions.

The abbreviation rules are the jar's (``approx.`` loses its period, ``no.`` keeps it only
before a digit, single-letter initials keep it unless a sentence-initial word follows,
``etc.`` / ``inc.`` / ``mt.`` and the lexer's other lists keep it, in the case forms the
jar accepts), read off the jar and tested against it on a generated abbreviation-heavy
corpus. Known differences with the jar (none occurs in TOD3Cap-style captions):

* the jar reads all captions as one text, so a caption that *ends* in a single letter or
  ``no.``-like word and a period is tokenized according to the start of the next line of
  its input file; :func:`ptb_tokenize` treats every caption as its own text (as the jar
  does for its last line);
* a number glued to a period and more text (``no.12.5``, ``car.5``) is split differently;
* non-ASCII punctuation is split off as a single-character token and not normalised
  (the jar maps e.g. curly quotes to `````/``''`` and then drops them);
* URLs, e-mail addresses, emoticons (``:]``), ``@name``, ``#12`` and SGML tags are split at
  punctuation, and a number's trailing period before other punctuation (``131.:``) is
  split off; the jar keeps these together.

:func:`tokenize_all` tokenizes each distinct caption once, and each distinct whitespace
chunk once (a PTB token never spans whitespace), which is what makes it several times
faster than the jar; captions whose result depends on the text after a chunk take the
full path.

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

# The jar's abbreviation rules (CoreNLP 3.4.1 PTBLexer), read off the jar itself word by
# word and context by context (see tests/metrics/test_metrics_tokenize.py). A word followed
# by "." keeps the period as part of its token when:
#   * it is one of _KEEP_PERIOD (any context: "etc.", "mt.", "inc.", "jan.", ...), in any case
#     except that _KEEP_PERIOD_CAPITALISED ("Mass.", "Pa.") need an upper-case first letter
#     and _KEEP_PERIOD_NOT_UPPER ("mfg.", "Pty.") must not be all upper case;
#   * it is a single ASCII letter, unless whitespace and a sentence-initial word from
#     _SENTENCE_STARTS follow ("J. Smith" keeps "j.", "a. The car" gives "a" ".");
#   * it is one of _KEEP_PERIOD_BEFORE_DIGIT and a digit follows, after at most one space
#     ("no. 5", "fig.3"; "no. The" and "no. cars" give "no" ".");
#   * the period is directly followed by "," ";" or ":" ("car., x" gives "car." ",").
# Everything else loses its period, which pycocoevalcap then drops ("approx." -> "approx").
_KEEP_PERIOD = frozenset("""
    jan feb mar apr jun jul aug sep sept oct nov dec mon tue tues wed thu thurs fri
    calif conn fla mich va ariz tenn md wis neb ky ala mo colo okla minn nev kan ind ga wyo mont vt
    inc co cos corp pty ptys pte ltd plc bancorp dept bhd assn univ intl sys invt elec natl mfg mtg
    tel est ext sq jr sr bros blvd rd esq etc al seq mr mrs ms dr drs prof profs sen sens rep reps
    atty attys lt col gen messrs gov govs adm rev maj sgt cpl pvt mt capt st ste ave pres lieut hon
    brig cmdr comdr pfc spc supt supts det mme mlle alex cie cf ft vs bldg ct
""".split())
# the part of _KEEP_PERIOD (and all of _KEEP_PERIOD_CAPITALISED) that the lexer's ABBREV1 holds
# (months, days, states, companies, ...): glued to a single letter ("inc.a") they stay apart,
# where titles join it ("govs.a", like "car.a")
_SPLIT_FROM_LETTER = frozenset("""
    jan feb mar apr jun jul aug sep sept oct nov dec mon tue tues wed thu thurs fri
    calif conn fla mich va ariz tenn md wis neb ky ala mo colo okla minn nev kan ind ga wyo mont vt
    inc co cos corp pty ptys pte ltd plc bancorp bhd assn univ intl sys
    tel est ext sq jr sr bros blvd rd esq etc al seq ct bldg
""".split())
_KEEP_PERIOD_CAPITALISED = frozenset("ark del ill la mass miss ore pa tex wash".split())
_KEEP_PERIOD_NOT_UPPER = frozenset("mfg mtg pte pty ptys".split())
_KEEP_PERIOD_BEFORE_DIGIT = frozenset("no nos fig figs pp ca art prop op".split())
_SENTENCE_STARTS = (
    "A An After As At But He Her Here However If In It Last Many Mr. Now Once One Other Our She Since "
    "So Some Such That The Their Then There These They This We What When While Yet You"
).split()
# first letter upper case, the rest in any case ("THE" counts, "the" does not), then a space or the end
_AFTER_INITIAL_SPLITS = re.compile(
    r"\s+(?:" + "|".join(w[0] + (f"(?i:{re.escape(w[1:])})" if len(w) > 1 else "") for w in _SENTENCE_STARTS)
    + r")(?=\s|$)"
)
_DIGIT_AHEAD = re.compile(r"\s?\d")
_ASCII_LETTERS = frozenset("abcdefghijklmnopqrstuvwxyz")
# Words the PTB lexer splits into two tokens.
_SPLIT_WORDS = {"cannot": ("can", "not"), "gonna": ("gon", "na"), "gotta": ("got", "ta"),
                "wanna": ("wan", "na"), "lemme": ("lem", "me"), "gimme": ("gim", "me")}

_TOKEN = re.compile(
    r"""
    (?P<abbr>(?:(?:[a-z]\.){2,}|(?:ph|ed)\.d\.)(?![^\W_]))  # e.g. u.s. ph.d. (i.e.a is dotted)
  | (?P<dotted>[^\W\d_][^\W_]*(?:\.[^\W\d_][^\W_]*)+(?:-[^\W_]+)*)  # car.x  mr.smith (one token)
  | (?P<number>(?:(?<![^\W_])[+-])?\d+(?:[.,:]\d+)+)      # 10.5  1,000  12:30
  | (?P<decimal>(?<![^\W_])\.\d+)                          # .25
  | (?P<signed>(?<![^\W_])[+-]\d+(?![^\W_]))             # +12
  | (?P<hashtag>\#[^\W_]+)
  | (?P<em>(?<![^\W_])'em(?![^\W_]))
  | (?P<clitic>(?<![^\W_])'(?:s|re|ve|ll|d|m)(?![^\W_]))  # a standalone 's
  | (?P<word>[^\W_]+(?:[-/'&][^\W_]+)*)              # car  left-front  m/s  3rd
  | (?P<ellipsis>\.\.\.+)
  | (?P<dashes>--+)
  | (?P<quote2>``|''|")
  | (?P<other>\S)
    """,
    re.VERBOSE | re.IGNORECASE,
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


def _depends_on_next_word(word: str) -> bool:
    """Whether ``word.`` keeps its period depending on what follows the period."""
    return (len(word) == 1 and word in _ASCII_LETTERS) or word in _KEEP_PERIOD_BEFORE_DIGIT


def _keeps_period_anywhere(original: str) -> bool:
    """Whether ``original.`` is one of the jar's abbreviations that keep their period in any context."""
    word = original.lower()
    if word in _KEEP_PERIOD:
        return not (word in _KEEP_PERIOD_NOT_UPPER and original.isupper())
    return word in _KEEP_PERIOD_CAPITALISED and original[:1].isupper()


def _is_abbreviation_and_letter(dotted: str) -> bool:
    """Whether the jar splits a ``word.x`` run into ``word.`` and ``x`` (ABBREV1 words before one letter)."""
    head, _, tail = dotted.rpartition(".")
    if len(tail) == 1 and head.lower() in ("ph.d", "ed.d"):
        return True
    if len(tail) != 1 or "." in head or not _keeps_period_anywhere(head):
        return False
    return head.lower() in _SPLIT_FROM_LETTER or head.lower() in _KEEP_PERIOD_CAPITALISED


def _keeps_period(original: str, text: str, after: int) -> bool:
    """The jar's rule for the word ``original`` directly followed by a period ending at ``text[after]``."""
    if text[after:after + 1] in (",", ";", ":"):
        return True
    if _keeps_period_anywhere(original):
        return True
    word = original.lower()
    if len(word) == 1 and word in _ASCII_LETTERS:
        return _AFTER_INITIAL_SPLITS.match(text, after) is None
    if word in _KEEP_PERIOD_BEFORE_DIGIT:
        return _DIGIT_AHEAD.match(text, after) is not None
    return False


def _ptb_tokens(text: str) -> tuple[list[str], bool]:
    """PTB tokens of ``text`` and whether its last period's fate depends on text after ``text``."""
    tokens: list[str] = []
    last_word, last_end, tail_dependent = None, -1, False
    for match in _TOKEN.finditer(text):
        kind, value = match.lastgroup, match.group().lower()
        tail_dependent = False
        if kind == "other" and value == "." and last_word is not None and last_end == match.start():
            tail_dependent = match.end() == len(text) and _depends_on_next_word(last_word.lower())
            if _keeps_period(last_word, text, match.end()):
                tokens[-1] += "."
                last_word = None
                continue
        last_word = None
        if kind == "dotted" and _is_abbreviation_and_letter(match.group()):
            tokens.extend([value[:-1], value[-1]])  # "inc.a": "inc." and "a", where "car.a" is one token
            continue
        if kind == "word":
            parts = _split_word(value)
            tokens.extend(parts)
            if len(parts) == 1 and not any(c in value for c in "/'&"):
                last_word, last_end = match.group(), match.end()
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
    return tokens, tail_dependent


def _drop_punctuation(tokens: list[str]) -> str:
    return " ".join(t for t in tokens if t not in PTB_PUNCTUATIONS)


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
    return _drop_punctuation(_ptb_tokens(text.replace("\n", " "))[0])


class _ChunkCache(dict):
    """Whitespace chunk -> its tokens after punctuation removal, computed on first use.

    A PTB token never spans whitespace, and the lexer's look-ahead across whitespace only
    matters for a chunk that ends in a single letter or ``no.``-like word and a period:
    such chunks map to :data:`_NEEDS_CONTEXT` and their caption takes the full path.
    """

    def __missing__(self, chunk: str) -> str:
        tokens, dependent = _ptb_tokens(chunk)
        value = self[chunk] = _NEEDS_CONTEXT if dependent else _drop_punctuation(tokens)
        return value


_NEEDS_CONTEXT = "\x00"  # a caption containing it (rare) simply takes the full path
_CHUNK_CACHE_LIMIT = 1 << 20  # distinct chunks kept before the cache starts over (bounded memory)


_CHUNKS = _ChunkCache()
"""Shared across calls: ``DenseCaptioning.update`` tokenizes one batch at a time, and the
chunks of driving captions ("meters", "left-front", "12.5") repeat from batch to batch."""


_SEPARATOR = "\x01"
"""Put between captions as a chunk of its own by :func:`_ptb_tokenize_many`: the lexer keeps it
as one token, so it marks the caption boundaries in the tokenized batch."""


_BLOCK = 2048
"""Captions tokenized per block by :func:`_ptb_tokenize_many` (small enough to stay in the CPU cache)."""


def _ptb_tokenize_many(texts: list[str]) -> list[str]:
    """:func:`ptb_tokenize` of many captions through the chunk cache (same result).

    Each block of :data:`_BLOCK` captions is split into chunks, looked up and joined as
    one string, with :data:`_SEPARATOR` between captions: a few C-level passes instead of
    a split, a join and four checks per caption. Captions that hold the
    separator themselves take :func:`_ptb_tokenize_each`.
    """
    out: list[str] = []
    for start in range(0, len(texts), _BLOCK):
        out += _ptb_tokenize_block(texts[start:start + _BLOCK])
    return out


def _ptb_tokenize_block(texts: list[str]) -> list[str]:
    """:func:`_ptb_tokenize_many` of one block of captions."""
    if not texts:
        return []
    joined = f" {_SEPARATOR} ".join(texts)
    if joined.count(_SEPARATOR) != len(texts) - 1:
        return _ptb_tokenize_each(texts)
    cache = _CHUNKS
    tokens = " ".join(list(map(cache.__getitem__, joined.split())))
    out = list(map(str.strip, tokens.split(_SEPARATOR)))
    if "  " in tokens:  # a chunk of punctuation only gave "" inside a caption (rare)
        out = [" ".join(tok.split()) if "  " in tok else tok for tok in out]
    if _NEEDS_CONTEXT in tokens:
        out = [ptb_tokenize(text) if _NEEDS_CONTEXT in tok else tok for text, tok in zip(texts, out)]
    if len(cache) > _CHUNK_CACHE_LIMIT:
        cache.clear()
    return out


def _ptb_tokenize_each(texts: list[str]) -> list[str]:
    """:func:`_ptb_tokenize_many` caption by caption (for captions that hold :data:`_SEPARATOR`)."""
    cache = _CHUNKS
    lookup = cache.__getitem__
    out = []
    for text in texts:
        joined = " ".join(map(lookup, text.split()))
        if _NEEDS_CONTEXT in joined:
            joined = ptb_tokenize(text)
        elif "  " in joined or joined[:1] == " " or joined[-1:] == " ":
            joined = " ".join(joined.split())  # chunks that were all punctuation
        out.append(joined)
        if len(cache) > _CHUNK_CACHE_LIMIT:
            cache.clear()
    return out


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


def tokenize_all(texts: Iterable[str], tokenizer: str = "ptb", workers: int | None = 1) -> list[str]:
    """Tokenize many captions, computing each distinct caption once.

    Args:
        texts: raw captions.
        tokenizer: ``"ptb"`` (:func:`ptb_tokenize`), ``"tod3cap"`` (:func:`tod3cap_tokenize`)
            or ``"none"`` (returned unchanged).
        workers: ``2`` tokenizes half of the distinct PTB captions in a forked process;
            ``None`` decides by corpus size and free cores (see ``resolve_workers``).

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
    from mta_plugin.metrics.functional._parallel import Deferred, paused_gc, resolve_workers

    with paused_gc():
        distinct = list(dict.fromkeys(texts))
        if tokenizer == "ptb":
            half = len(distinct) // 2
            parallel = resolve_workers(workers, len(distinct)) > 1
            second = Deferred(_ptb_tokenize_many, distinct[half:], parallel=parallel) if parallel else None
            tokenized = _ptb_tokenize_many(distinct[:half] if parallel else distinct)
            if second is not None:
                tokenized += second.result()
        else:
            tokenized = list(map(fn, distinct))
        return list(map(dict(zip(distinct, tokenized)).__getitem__, texts))


_TOKENIZERS = {"ptb": ptb_tokenize, "tod3cap": tod3cap_tokenize}
