"""tokenize on a store where one episode's flow lost a chunk: that episode fails in one line, the others land."""

from synthetic import pattern_store


def test_tokenize_skips_a_damaged_flow(tmp_path, cli):
    store = pattern_store(tmp_path / "s.zarr", episodes_per_pattern=1, t=24)
    run = tmp_path / "tok"
    cli("train-tokenizer", "--store", store.root, "--out", run, "--preset", "tiny", "--horizon", "8",
        "--steps", "2", "--seed", "0")
    eps = store.episodes()
    bad = eps[0]
    (bad.path / "flow" / "synthetic" / "flow" / "c" / "1" / "0" / "0" / "0").unlink()
    r = cli("tokenize", "--store", store.root, "--tokenizer", run, ok=False)
    assert r.exit_code != 0 and "Traceback" not in r.output
    assert sum(bad.id in line for line in r.output.splitlines()) == 1, r.output
    assert "chunk c/1/0/0/0 is missing" in r.output
    assert [e.id for e in store.episodes() if e.product_names("skills")] == [e.id for e in eps[1:]]
