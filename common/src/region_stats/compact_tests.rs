//! The compact form: round trip, equivalence with the JSON path's merge, refusals, size.

use super::compact::{lifting_digest, CompactLearning, COMPACT_FORMAT, HEADER_BYTES, MAX_BYTES};
use super::testing::{learn, set_with, transitions, A_TRUE, B_TRUE};
use super::{LearningError, SwabLearning};

/// Each region's count, `F'^2` sum, `G` and `H` as bits (`S` apart: [`outputs_agree`]).
fn sums(l: &SwabLearning) -> Vec<(usize, u64, u64, Vec<u64>)> {
    let mut out: Vec<_> = l
        .regions
        .iter()
        .map(|r| {
            let a = &r.accumulator;
            let mut bits = Vec::new();
            for m in [a.gram(), a.cross()] {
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

/// `S` of every region of `a` and `b` agree to 1e-12 relative. Format 2 reads `S` from `G` (the identity
/// lifting's outputs are its state columns), which holds the same sum as the accumulator's own `S` added in
/// another order: they differ by rounding, at most ~n eps of the sum of |terms| (here n <= 1500, eps 1.1e-16,
/// so ~2e-13); 1e-12 leaves a margin and still catches a wrong column or row (another sum altogether).
fn outputs_agree(a: &SwabLearning, b: &SwabLearning) {
    assert_eq!(a.regions.len(), b.regions.len());
    for ra in &a.regions {
        let rb = b.regions.iter().find(|r| r.region == ra.region).expect("same regions");
        let (sa, sb) = (ra.accumulator.output_cross(), rb.accumulator.output_cross());
        assert_eq!((sa.nrows(), sa.ncols()), (sb.nrows(), sb.ncols()));
        let scale = (0..sa.nrows())
            .flat_map(|i| (0..sa.ncols()).map(move |j| (i, j)))
            .fold(0.0f64, |m, (i, j)| m.max(sa[(i, j)].abs()));
        for i in 0..sa.nrows() {
            for j in 0..sa.ncols() {
                let d = (sa[(i, j)] - sb[(i, j)]).abs();
                assert!(d <= 1e-12 * scale, "S[{i}][{j}]: {} vs {}", sa[(i, j)], sb[(i, j)]);
            }
        }
    }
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
    outputs_agree(&back, &l);
}

#[test]
fn merging_compact_swabs_equals_the_json_path() {
    // The old path: each swab through its JSON form, merged with `SwabLearning::merge`. Both add the same
    // f64 values in the same order, so G, H and the F'^2 sums agree bit for bit (no tolerance needed); S is
    // read from G on the compact path ([`outputs_agree`]).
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
    outputs_agree(&new, &old);
}

/// Format 1 of `l` (every region's `S` carried, the reserved field 0), as older stores keep it.
fn format_1(l: &SwabLearning, digest: &[u8; 32]) -> Vec<u8> {
    let two = l.to_compact(digest).unwrap();
    let mut out = two[..HEADER_BYTES].to_vec();
    out[4..6].copy_from_slice(&1u16.to_le_bytes());
    out[HEADER_BYTES - 2..HEADER_BYTES].copy_from_slice(&0u16.to_le_bytes());
    let mut regions: Vec<_> = l.regions.iter().collect();
    regions.sort_by_key(|r| r.region);
    let mut at = HEADER_BYTES;
    for r in regions {
        let (g, h, s) = (r.accumulator.gram(), r.accumulator.cross(), r.accumulator.output_cross());
        let carried = 16 + 8 * (1 + g.nrows() * (g.nrows() + 1) / 2 + h.nrows() * h.ncols());
        out.extend_from_slice(&two[at..at + carried]);
        at += carried;
        for i in 0..s.nrows() {
            for j in 0..s.ncols() {
                out.extend_from_slice(&s[(i, j)].to_le_bytes());
            }
        }
    }
    assert_eq!(at, two.len());
    out
}

#[test]
fn format_1_statistics_with_their_output_sums_are_still_read() {
    let set = set_with(A_TRUE, B_TRUE);
    let d = lifting_digest(&set);
    let l = swab(6);
    let old = format_1(&l, &d);
    assert_eq!(old.len(), l.to_compact(&d).unwrap().len() + 8 * 4, "S: M 2 x ny 2 values more");
    let c = CompactLearning::decode(&old).unwrap();
    assert_eq!(c.output_from_gram, None);
    c.check(&set, &d).unwrap();
    let back = SwabLearning::from_compact(&set, &c).unwrap();
    // Carried as they were summed: S too is bit for bit.
    assert_eq!(sums(&back), sums(&l));
    let s_bits = |l: &SwabLearning| -> Vec<u64> {
        let mut regions: Vec<_> = l.regions.iter().collect();
        regions.sort_by_key(|r| r.region);
        let mut bits = Vec::new();
        for r in regions {
            let s = r.accumulator.output_cross();
            bits.extend((0..s.nrows()).flat_map(|i| (0..s.ncols()).map(move |j| s[(i, j)].to_bits())));
        }
        bits
    };
    assert_eq!(s_bits(&back), s_bits(&l));
}

#[test]
fn output_sums_left_out_must_match_the_lifting_they_claim() {
    let set = set_with(A_TRUE, B_TRUE);
    let d = lifting_digest(&set);
    let mut bytes = swab(7).to_compact(&d).unwrap();
    assert_eq!(&bytes[4..6], &COMPACT_FORMAT.to_le_bytes());
    // The identity block is at 0: the field holds 1 + 0.
    assert_eq!(&bytes[HEADER_BYTES - 2..HEADER_BYTES], &1u16.to_le_bytes());
    bytes[HEADER_BYTES - 2..HEADER_BYTES].copy_from_slice(&9u16.to_le_bytes());
    assert!(refusal(&bytes).contains("outside the 2 lifted states"), "{}", refusal(&bytes));
    bytes[HEADER_BYTES - 2..HEADER_BYTES].copy_from_slice(&2u16.to_le_bytes()); // offset 1: y = z[1..3]
    assert!(refusal(&bytes).contains("outside the 2 lifted states"));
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
    assert!(refusal(&format).contains("compact format 9 is not supported (expected 1 to 2)"));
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
    // p = 4, M = 2, ny = 2: per region 16 bytes + 8 x (1 + 10 + 8), S being G's identity columns; the JSON
    // form is ~4x larger.
    let set = set_with(A_TRUE, B_TRUE);
    let l = swab(4);
    let bytes = l.to_compact(&lifting_digest(&set)).unwrap();
    assert_eq!(bytes.len(), HEADER_BYTES + 16 + 8 * (1 + 10 + 8));
    let json = serde_json::to_vec(&l).unwrap().len();
    // Here 228 bytes against 911 (the JSON form carries the lifting too); at p = 37, 16.0 KB against ~56 KB.
    assert!(bytes.len() * 3 < json, "compact {} bytes vs JSON {json}", bytes.len());
}
