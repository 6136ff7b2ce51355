//! Tokenizer ids identical to Hugging Face's TextTokenizerFast (tokenizers 0.21.4) on the
//! fixture's 20 sentences.

use std::path::PathBuf;

use models::tokenizer::TextTokenizer;

fn dir() -> PathBuf {
    std::env::var_os("PARAVLA_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared"))
        .join("fixtures/models/tokenizer")
}

#[test]
fn ids_and_pieces_match_the_fixture() {
    let tok = TextTokenizer::from_folder(&dir()).unwrap();
    let io: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir().join("io.json")).unwrap()).unwrap();
    let tests = io["tests"].as_array().unwrap();
    assert_eq!(tests.len(), 20);
    for t in tests {
        let text = t["text"].as_str().unwrap();
        let e = tok.encode(text).unwrap();
        let want: Vec<u32> = t["ids"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as u32)
            .collect();
        assert_eq!(e.ids, want, "{text:?}");
        assert_eq!(*e.ids.last().unwrap(), 1, "EOS appended");
        let pieces: Vec<String> = t["tokens"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap().to_string())
            .collect();
        assert_eq!(e.tokens, pieces, "{text:?}");
    }
    assert!(tok
        .encode_instruction("   ")
        .unwrap_err()
        .to_string()
        .contains("empty"));
    assert_eq!(
        tok.encode_instruction("a").unwrap(),
        tok.encode("a").unwrap()
    );
    assert!(TextTokenizer::from_file(&dir().join("nope.json"))
        .err()
        .unwrap()
        .to_string()
        .contains("nope.json"));
}
