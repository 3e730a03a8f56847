//! What a name and a key may look like.

/// The longest scenario, node, process or figure name (characters): a
/// name becomes part of keys, file names and iceoryx2 service names.
pub const MAX_NAME: usize = 64;

pub fn valid_name(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= MAX_NAME
        && s.chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_' || c == '-')
}

pub fn valid_key(s: &str) -> bool {
    !s.is_empty() && s.split('/').all(valid_name)
}
