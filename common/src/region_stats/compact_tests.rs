//! The compact form: round trip, equivalence with the JSON path's merge, refusals, size.

use super::compact::{lifting_digest, CompactLearning, HEADER_BYTES, MAX_BYTES};
use super::testing::{learn, set_with, transitions, A_TRUE, B_TRUE};
use super::{LearningError, SwabLearning};

fn sums(l: &SwabLearning) -> Vec<(usize, u64, u64, Vec<u64>)> {
    let mut out: Vec<_> = l
        .regions
        .iter()
        .map(|r| {
            let a = &r.accumulator;
            let mut bits = Vec::new();
            for m in [a.gram(), a.cross(), a.output_cross()] {
                for i in 0..m.nrows() {
                    for j in 0..m.ncols() {
                        bits.push(m[(i, j)].to_bits());
                    }
                }
            }
            (r.region, a.count(), r.next_force_sq_sum.to_bits(), bits)
        })
        .collect();
    out.sort_by_key(|r| r.0);
    out
}

fn swab(seed: u64) -> SwabLearning {
    let set = set_with(A_TRUE, B_TRUE);
    learn(&set, &transitions(A_TRUE, B_TRUE, 300, 0.01, seed))
}

#[test]
fn the_compact_form_round_trips_bit_for_bit() {
    let set = set_with(A_TRUE, B_TRUE);
    let d = lifting_digest(&set);
    let l = swab(1);
    let bytes = l.to_compact(&d).unwrap();
    let c = CompactLearning::decode(&bytes).unwrap();
    c.check(&set, &d).unwrap();
    assert_eq!(c.samples(), 300);
    let back = SwabLearning::from_compact(&set, &c).unwrap();
    back.check(&set).unwrap();
    assert_eq!(sums(&back), sums(&l));
}

#[test]
fn merging_compact_swabs_equals_the_json_path() {
    // The old path: each swab through its JSON form, merged with `SwabLearning::merge`. Both add the same
    // f64 values in the same order, so they agree bit for bit (no tolerance needed).
    let set = set_with(A_TRUE, B_TRUE);
    let d = lifting_digest(&set);
    let mut old = SwabLearning::new(&set);
    let mut new = SwabLearning::new(&set);
    for seed in 1..=5 {
        let l = swab(seed);
        let json: SwabLearning = serde_json::from_str(&serde_json::to_string(&l).unwrap()).unwrap();
        old.merge(&json).unwrap();
        let c = CompactLearning::decode(&l.to_compact(&d).unwrap()).unwrap();
        c.check(&set, &d).unwrap();
        new.merge_compact(&set, &c).unwrap();
    }
    assert_eq!(new.samples(), 1500);
    assert_eq!(sums(&new), sums(&old));
}

fn refusal(bytes: &[u8]) -> String {
    match CompactLearning::decode(bytes) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("decoded {} corrupt bytes", bytes.len()),
    }
}

#[test]
fn corrupt_statistics_are_refused_naming_the_field() {
    let set = set_with(A_TRUE, B_TRUE);
    let d = lifting_digest(&set);
    let good = swab(2).to_compact(&d).unwrap();
    // p = 2 states + 1 input + affine = 4: region values start after the header and the region's
    // 16 bytes of index and count, with next_force_sq_sum first, then the 10 values of G's lower triangle.
    let value = |k: usize| HEADER_BYTES + 16 + 8 * k;
    let put = |at: usize, v: f64| {
        let mut b = good.clone();
        b[at..at + 8].copy_from_slice(&v.to_le_bytes());
        b
    };
    assert!(refusal(&put(value(3), f64::NAN)).contains("regions[0].gram_lower[2]: NaN is not finite"));
    assert!(refusal(&put(value(11), f64::INFINITY)).contains("regions[0].cross[0]: inf is not finite"));
    assert!(refusal(&put(value(0), -1.0)).contains("regions[0].next_force_sq_sum"));
    assert!(refusal(&put(value(1), -1.0)).contains("diagonal entry 0 is negative"));
    assert!(refusal(&good[..good.len() - 1]).contains("take exactly"));
    let mut longer = good.clone();
    longer.extend_from_slice(&[0; 8]);
    assert!(refusal(&longer).contains("take exactly"));
    assert!(refusal(&vec![0; MAX_BYTES + 1]).contains("the limit is"));
    assert!(refusal(b"SWR").contains("magic"));
    let mut magic = good.clone();
    magic[0] = b'X';
    assert!(refusal(&magic).contains("magic"));
    let mut format = good.clone();
    format[4] = 9;
    assert!(refusal(&format).contains("compact format 9"));
    let mut count = good.clone();
    count[HEADER_BYTES + 8..HEADER_BYTES + 16].copy_from_slice(&0u64.to_le_bytes());
    assert!(refusal(&count).contains("regions[0].count"));
    let mut dims = good.clone();
    dims[48..50].copy_from_slice(&5u16.to_le_bytes()); // p = 5 != 2 + 1 + 1
    assert!(refusal(&dims).contains("is not M 2 + inputs 1 + affine 1"));
    let mut regions = good.clone();
    regions[6..8].copy_from_slice(&1000u16.to_le_bytes());
    assert!(refusal(&regions).contains("region_count"));
}

#[test]
fn statistics_of_another_lifting_or_region_are_refused() {
    let set = set_with(A_TRUE, B_TRUE);
    let d = lifting_digest(&set);
    let c = CompactLearning::decode(&swab(3).to_compact(&d).unwrap()).unwrap();
    let other = [7u8; 32];
    let e = c.check(&set, &other).unwrap_err();
    assert!(matches!(&e, LearningError::Wire { field, .. } if field == "lifting_sha256"), "{e}");
    let mut far = c.clone();
    far.regions[0].region = 3;
    assert!(matches!(far.check(&set, &d), Err(LearningError::UnknownRegion { region: 3, regions: 1 })));
    let mut bytes = swab(3).to_compact(&d).unwrap();
    bytes[HEADER_BYTES..HEADER_BYTES + 2].copy_from_slice(&3u16.to_le_bytes());
    let c = CompactLearning::decode(&bytes).unwrap();
    assert!(matches!(c.check(&set, &d), Err(LearningError::UnknownRegion { .. })));
}

#[test]
fn the_size_is_the_header_and_the_symmetric_sums_once() {
    // p = 4, M = 2, ny = 2: per region 16 bytes + 8 x (1 + 10 + 8 + 4); the JSON form is ~10x larger.
    let set = set_with(A_TRUE, B_TRUE);
    let l = swab(4);
    let bytes = l.to_compact(&lifting_digest(&set)).unwrap();
    assert_eq!(bytes.len(), HEADER_BYTES + 16 + 8 * (1 + 10 + 8 + 4));
    let json = serde_json::to_vec(&l).unwrap().len();
    // Here 260 bytes against 911 (the JSON form carries the lifting too); at p = 37, 17.7 KB against ~56 KB.
    assert!(bytes.len() * 3 < json, "compact {} bytes vs JSON {json}", bytes.len());
}
