//! The site map of each plant (`[sites]` in the coordinator's settings): the sites a round may name. A
//! dispatch naming a plant or a site outside the map is refused whole, so a typo or a stale plan never sends
//! a robot to a place the plant does not have.

use std::collections::{BTreeMap, BTreeSet};

/// Plant -> its sites. Empty: no map configured, and every site a dispatch names is taken (and stored).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SiteRegistry {
    plants: BTreeMap<String, BTreeSet<String>>,
}

/// How many of a plant's sites a refusal lists before it says "and N more".
const LISTED: usize = 8;

impl SiteRegistry {
    pub fn new(plants: BTreeMap<String, BTreeSet<String>>) -> Self {
        SiteRegistry { plants }
    }

    /// Whether a map is configured at all.
    pub fn is_configured(&self) -> bool {
        !self.plants.is_empty()
    }

    /// The refusal of a round naming `site` of `plant`, or `None` when the plant has it (or no map is set).
    pub fn refusal(&self, plant: &str, site: &str) -> Option<String> {
        if !self.is_configured() {
            return None;
        }
        let Some(sites) = self.plants.get(plant) else {
            let known: Vec<&str> = self.plants.keys().map(String::as_str).collect();
            return Some(format!(
                "plant {plant} has no site map ([sites] lists plants {}); add `{plant} = [...]` to [sites]; \
                 nothing was dispatched",
                known.join(", ")
            ));
        };
        if sites.contains(site) {
            return None;
        }
        let mut listed: Vec<&str> = sites.iter().take(LISTED).map(String::as_str).collect();
        if sites.len() > LISTED {
            listed.push("...");
        }
        Some(format!(
            "site {site} is unknown to plant {plant} ([sites] {plant} has {} sites: {}); check the site id or \
             add it to the plant's site map; nothing was dispatched",
            sites.len(),
            listed.join(", ")
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn registry() -> SiteRegistry {
        let mut m = BTreeMap::new();
        m.insert("p1".to_string(), ["drain-1", "belt-2"].into_iter().map(String::from).collect());
        SiteRegistry::new(m)
    }

    #[test]
    fn a_site_or_plant_outside_the_map_is_refused_naming_it() {
        let r = registry();
        assert_eq!(r.refusal("p1", "drain-1"), None);
        let why = r.refusal("p1", "drian-1").expect("refused");
        assert!(why.contains("site drian-1 is unknown to plant p1") && why.contains("belt-2"), "{why}");
        let why = r.refusal("p9", "drain-1").expect("refused");
        assert!(why.contains("plant p9 has no site map") && why.contains("p1"), "{why}");
    }

    #[test]
    fn without_a_map_every_site_is_taken() {
        assert_eq!(SiteRegistry::default().refusal("p1", "anything"), None);
    }
}
