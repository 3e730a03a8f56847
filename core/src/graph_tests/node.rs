use crate::graph::Graph;
use crate::node::*;

#[test]
fn direct_sources_are_the_periodic_producers_of_an_input() {
    let src = include_str!("../../../launch/graphs/mrrc_manipulator.toml");
    let g = Graph::from_toml(&crate::kinds::builtin(), "mrrc_manipulator.toml", src, &[]).unwrap();
    let ctl = g.node("controller").unwrap();
    let d = direct_sources(&g, ctl);
    let keys = ctl.input_keys();
    assert_eq!(d.len(), keys.len());
    for ((_, key), s) in keys.iter().zip(&d) {
        let producer = g
            .nodes
            .iter()
            .find(|n| n.outputs().iter().any(|(_, k)| k == key))
            .unwrap();
        assert_eq!(s.is_some(), producer.kind.spec().entry().periodic, "{key}");
    }
    assert!(d.iter().any(|s| s.is_some()) && d.iter().any(|s| s.is_none()));
}
