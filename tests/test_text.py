"""Tokenizers and prompt formats, against tiny tokenizers trained here with the libraries themselves."""

import dataclasses
import json

import pytest
import sentencepiece
import tokenizers
from tokenizers import decoders, models, normalizers, pre_tokenizers, trainers

from cronus_jax.text import (
    PROMPT_FORMATS,
    ByteTokenizer,
    HFTokenizer,
    SentencePieceTokenizer,
    TokenizerError,
    encode_prompt,
    load_tokenizer,
    pad_batch,
    prompt_ids,
    prompt_text,
)

CORPUS = [
    "You are Qwen, created by Alibaba Cloud. You are a helpful assistant.",
    "In: What action should the robot take to pick up the coke can?\nOut: ",
    "What action should the robot take to put the carrot on the plate?",
    "open the top drawer and place the apple into it",
    "move the blue block 3 cm to the left of the red bowl",
    "close the microwave door, then stack the green cup on the yellow cup.",
]
INSTRUCTION = "Put The Carrot On The Plate"
MESSAGE = "What action should the robot take to put the carrot on the plate?"
QWEN_TEXT = ("<|im_start|>system\nYou are Qwen, created by Alibaba Cloud. You are a helpful assistant.<|im_end|>\n"
             f"<|im_start|>user\n{MESSAGE}<|im_end|>\n<|im_start|>assistant\n")


@pytest.fixture(scope="module")
def qwen_dir(tmp_path_factory):
    """A byte-level BPE like Qwen2.5's (NFC, GPT-2 byte alphabet), special tokens added after the merges."""
    tok = tokenizers.Tokenizer(models.BPE())
    tok.normalizer = normalizers.NFC()
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=400, initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
                                  show_progress=False)
    tok.train_from_iterator(CORPUS * 4, trainer)
    tok.add_special_tokens(["<|endoftext|>", "<|im_start|>", "<|im_end|>"])
    folder = tmp_path_factory.mktemp("qwen")
    tok.save(str(folder / "tokenizer.json"))
    return folder


@pytest.fixture(scope="module")
def llama_dir(tmp_path_factory):
    """A sentencepiece BPE trained with Llama-2's settings (identity normalisation, dummy prefix, byte fallback)."""
    folder = tmp_path_factory.mktemp("llama")
    corpus = folder / "corpus.txt"
    corpus.write_text("\n".join(CORPUS * 4), encoding="utf-8")
    sentencepiece.SentencePieceTrainer.train(
        input=str(corpus), model_prefix=str(folder / "tokenizer"), vocab_size=300, model_type="bpe",
        unk_id=0, bos_id=1, eos_id=2, pad_id=-1, byte_fallback=True, character_coverage=1.0,
        normalization_rule_name="identity", remove_extra_whitespaces=False, add_dummy_prefix=True,
        split_digits=True, allow_whitespace_only_pieces=True, hard_vocab_limit=False, minloglevel=2)
    (folder / "tokenizer.vocab").unlink()
    return folder


def _own_suffix(name, tok):
    """The named format with its suffix ids re-pointed at the tiny tokenizer's ids for the same tokens."""
    fmt = PROMPT_FORMATS[name]
    return dataclasses.replace(fmt, suffix=tuple((token, tok.token_to_id(token)) for token, _ in fmt.suffix))


# ---------------------------------------------------------------- prompt text


def test_prompt_texts_are_exactly_the_release_strings():
    assert prompt_text(INSTRUCTION, "qwen2") == QWEN_TEXT
    assert PROMPT_FORMATS["llama2"].template == "In: {message}\nOut: "
    # Prismatic's PurePromptBuilder.get_prompt() rstrips; the space comes back as the suffix id 29871.
    assert prompt_text(INSTRUCTION, "llama2") == f"In: {MESSAGE}\nOut:"
    assert prompt_text(INSTRUCTION, "bytes") == MESSAGE
    assert PROMPT_FORMATS["llama2"].suffix == (("\u2581", 29871), ("</s>", 2))
    assert PROMPT_FORMATS["qwen2"].suffix == (("\u0120", 220), ("<|im_end|>", 151645))


def test_byte_prompt_is_unchanged():
    tok = ByteTokenizer()
    ids = encode_prompt(INSTRUCTION, tok)
    assert ids == [256] + list(MESSAGE.encode()) + [257]
    assert prompt_ids(INSTRUCTION, tok, "bytes") == ids
    assert tok.decode(ids) == MESSAGE
    assert tok.cognition_suffix == [tok.eos_id]
    padded, mask = pad_batch([ids], tok.pad_id, len(ids) + 2)
    assert padded[0, -2:].tolist() == [258, 258] and mask.sum() == len(ids)


# ---------------------------------------------------------------- HF tokenizer.json (Qwen-like)


def test_hf_tokenizer_matches_tokenizers_and_transformers(qwen_dir):
    tok = HFTokenizer(qwen_dir)
    ref = tokenizers.Tokenizer.from_file(str(qwen_dir / "tokenizer.json"))
    ids = tok.encode(QWEN_TEXT)
    assert ids == ref.encode(QWEN_TEXT, add_special_tokens=False).ids == ref.encode(QWEN_TEXT).ids
    assert tok.decode(ids) == ref.decode(ids, skip_special_tokens=False) == QWEN_TEXT
    assert tok.vocab_size == ref.get_vocab_size()
    assert tok.bos_id is None and tok.eos_id == tok.pad_id == ref.token_to_id("<|endoftext|>")

    transformers = pytest.importorskip("transformers")
    fast = transformers.PreTrainedTokenizerFast(tokenizer_file=str(qwen_dir / "tokenizer.json"))
    assert fast(QWEN_TEXT)["input_ids"] == ids  # add_special_tokens=True adds nothing, as for Qwen
    assert fast.decode(ids) == tok.decode(ids)
    assert fast.convert_ids_to_tokens(ids[:1]) == ["<|im_start|>"]


def test_hf_special_tokens_come_from_tokenizer_config(qwen_dir, tmp_path):
    (tmp_path / "tokenizer.json").write_bytes((qwen_dir / "tokenizer.json").read_bytes())
    config = {"bos_token": None, "eos_token": "<|im_end|>", "pad_token": "<|endoftext|>"}
    (tmp_path / "tokenizer_config.json").write_text(json.dumps(config))
    tok = HFTokenizer(tmp_path / "tokenizer.json")
    assert tok.bos_id is None
    assert (tok.eos_id, tok.pad_id) == (tok.token_to_id("<|im_end|>"), tok.token_to_id("<|endoftext|>"))
    with pytest.raises(TokenizerError, match="has no BOS token"):
        tok.encode("hi", add_bos=True)

    config["pad_token"] = {"content": "<nope>"}
    (tmp_path / "tokenizer_config.json").write_text(json.dumps(config))
    with pytest.raises(TokenizerError, match="'<nope>'"):
        HFTokenizer(tmp_path)


def test_qwen_prompt_ids(qwen_dir):
    tok = HFTokenizer(qwen_dir)
    fmt = _own_suffix("qwen2", tok)
    ids = prompt_ids(INSTRUCTION, tok, fmt)
    assert ids[0] == tok.token_to_id("<|im_start|>")
    assert ids[-2:] == [tok.token_to_id("\u0120"), tok.token_to_id("<|im_end|>")]
    assert ids[:-2] == tok.encode(QWEN_TEXT)
    assert prompt_ids(INSTRUCTION.lower(), tok, fmt) == ids  # the instruction is lower-cased
    assert prompt_ids(INSTRUCTION, tok, fmt) != prompt_ids("open the drawer", tok, fmt)


# ---------------------------------------------------------------- sentencepiece (Llama-like)


def test_sentencepiece_tokenizer_matches_the_processor(llama_dir):
    tok = SentencePieceTokenizer(llama_dir / "tokenizer.model")
    sp = sentencepiece.SentencePieceProcessor(model_file=str(llama_dir / "tokenizer.model"))
    text = prompt_text(INSTRUCTION, "llama2")
    ids = tok.encode(text, add_bos=True)
    assert ids == sp.encode(text, add_bos=True) and ids[0] == 1
    assert tok.encode(text) == sp.encode(text)
    assert tok.decode(ids) == sp.decode(ids) == text
    assert (tok.bos_id, tok.eos_id, tok.pad_id, tok.vocab_size) == (1, 2, 2, sp.get_piece_size())
    assert tok.token_to_id("</s>") == 2 and tok.token_to_id("<unk>") == 0 and tok.token_to_id("no-such-piece") is None
    assert tok.id_to_token(tok.vocab_size) is None


def test_llama_prompt_ids(llama_dir):
    tok = SentencePieceTokenizer(llama_dir)
    fmt = _own_suffix("llama2", tok)
    ids = prompt_ids(INSTRUCTION, tok, fmt)
    space = tok.token_to_id("\u2581")
    assert ids[0] == tok.bos_id == 1
    assert ids[-2:] == [space, 2]
    assert ids[:-2] == tok.encode(f"In: {MESSAGE}\nOut:", add_bos=True)
    assert ids[-3] != space  # the template's trailing space is not tokenized twice
    assert tok.decode(ids) == f"In: {MESSAGE}\nOut: "


def test_llama_against_transformers(llama_dir, tmp_path):
    """transformers' Llama tokenizer on the same model file, and its tokenizer.json through HFTokenizer."""
    transformers = pytest.importorskip("transformers")
    folder = tmp_path / "sp"
    folder.mkdir()
    (folder / "tokenizer.model").write_bytes((llama_dir / "tokenizer.model").read_bytes())
    (folder / "tokenizer_config.json").write_text(json.dumps(
        {"tokenizer_class": "LlamaTokenizer", "add_bos_token": True, "add_eos_token": False,
         "bos_token": "<s>", "eos_token": "</s>", "unk_token": "<unk>", "pad_token": None}))
    try:
        ref = transformers.LlamaTokenizerFast.from_pretrained(str(folder))
    except (ImportError, OSError, ValueError) as e:  # e.g. a transformers that wants protobuf to convert
        pytest.skip(f"transformers cannot load a sentencepiece model offline here: {e}")
    text = prompt_text(INSTRUCTION, "llama2")
    expected = SentencePieceTokenizer(llama_dir).encode(text, add_bos=True)
    assert ref(text)["input_ids"] == expected  # add_special_tokens=True gives only BOS, as the release
    assert ref.decode(expected, skip_special_tokens=True) == text

    saved = tmp_path / "hf"
    ref.save_pretrained(str(saved))
    if not (saved / "tokenizer.json").is_file():
        pytest.skip("this transformers does not write tokenizer.json")
    tok = load_tokenizer(saved)
    assert isinstance(tok, HFTokenizer) and (tok.bos_id, tok.eos_id, tok.pad_id) == (1, 2, 2)
    assert tok.encode(text, add_bos=True) == expected
    fmt = _own_suffix("llama2", tok)
    assert prompt_ids(INSTRUCTION, tok, fmt) == prompt_ids(INSTRUCTION, SentencePieceTokenizer(llama_dir), fmt)


# ---------------------------------------------------------------- loading and errors


def test_load_tokenizer_picks_by_file(qwen_dir, llama_dir, tmp_path):
    assert isinstance(load_tokenizer("bytes"), ByteTokenizer)
    assert isinstance(load_tokenizer(qwen_dir), HFTokenizer)
    assert isinstance(load_tokenizer(qwen_dir / "tokenizer.json"), HFTokenizer)
    assert isinstance(load_tokenizer(llama_dir), SentencePieceTokenizer)
    assert isinstance(load_tokenizer(str(llama_dir / "tokenizer.model")), SentencePieceTokenizer)

    missing = tmp_path / "no-such-tokenizer"
    with pytest.raises(TokenizerError, match="no-such-tokenizer does not exist"):
        load_tokenizer(missing)
    with pytest.raises(TokenizerError, match="does not exist"):
        HFTokenizer(missing)
    with pytest.raises(TokenizerError, match="does not exist"):
        SentencePieceTokenizer(tmp_path)
    with pytest.raises(TokenizerError, match="neither tokenizer.json nor tokenizer.model"):
        load_tokenizer(tmp_path)
    (tmp_path / "vocab.txt").write_text("a\nb\n")
    with pytest.raises(TokenizerError, match="unknown tokenizer kind .*vocab.txt"):
        load_tokenizer(tmp_path / "vocab.txt")
    (tmp_path / "broken.json").write_text("[1, 2]")
    with pytest.raises(TokenizerError, match="broken.json is not a valid tokenizers JSON"):
        load_tokenizer(tmp_path / "broken.json")
    (tmp_path / "broken.model").write_text("not a model")
    with pytest.raises(TokenizerError, match="broken.model is not a valid sentencepiece model"):
        load_tokenizer(tmp_path / "broken.model")


def test_suffix_ids_must_exist_in_the_vocabulary(qwen_dir, llama_dir):
    with pytest.raises(TokenizerError, match="appends id 151645 .*no id 151645"):
        prompt_ids(INSTRUCTION, HFTokenizer(qwen_dir), "qwen2")
    with pytest.raises(TokenizerError, match="appends id 29871"):
        prompt_ids(INSTRUCTION, SentencePieceTokenizer(llama_dir), "llama2")
    with pytest.raises(TokenizerError, match="appends id 2 .*'</s>'"):  # id 2 exists but is another token
        fmt = dataclasses.replace(PROMPT_FORMATS["llama2"], suffix=(("</s>", 2),))
        prompt_ids(INSTRUCTION, HFTokenizer(qwen_dir), fmt)
    with pytest.raises(TokenizerError, match="unknown prompt format 'llama3'"):
        prompt_ids(INSTRUCTION, ByteTokenizer(), "llama3")


def test_first_token_must_be_a_single_token(qwen_dir, tmp_path):
    plain = tokenizers.Tokenizer.from_file(str(qwen_dir / "tokenizer.json"))
    data = json.loads(plain.to_str())
    data["added_tokens"] = [t for t in data["added_tokens"] if t["content"] != "<|im_start|>"]
    (tmp_path / "tokenizer.json").write_text(json.dumps(data))
    tok = HFTokenizer(tmp_path)
    with pytest.raises(TokenizerError, match="must start with the single token '<\\|im_start\\|>'"):
        prompt_ids(INSTRUCTION, tok, _own_suffix("qwen2", tok))
