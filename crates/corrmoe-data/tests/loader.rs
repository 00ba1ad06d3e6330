mod common;

use std::collections::HashSet;
use std::time::Instant;

use corrmoe_data::shard::epoch_permutation;
use corrmoe_data::{
    Batch, DataError, EvalPairs, Loader, LoaderConfig, LoaderState, Source, VIRTUAL_POINTS,
};

fn config(batch_size: usize, rank: usize, world: usize) -> LoaderConfig {
    LoaderConfig {
        batch_size,
        max_points: 100,
        seed: 17,
        rank,
        world,
        prefetch: 2,
        virt_cache: 1000,
    }
}

fn memory(len: usize) -> Source {
    Source::memory(common::varied_pairs(len, 1), 8).unwrap()
}

fn take(loader: &mut Loader, count: usize) -> Vec<Batch> {
    loader.by_ref().take(count).map(Result::unwrap).collect()
}

/// Concatenates rank batches in rank order.
fn concat(parts: &[Batch]) -> Batch {
    let mut out = parts[0].clone();
    for p in &parts[1..] {
        assert_eq!(p.n, out.n);
        out.xs.extend_from_slice(&p.xs);
        out.ys.extend_from_slice(&p.ys);
        out.rs.extend_from_slice(&p.rs);
        out.ts.extend_from_slice(&p.ts);
        out.virt.extend_from_slice(&p.virt);
        out.indices.extend_from_slice(&p.indices);
        out.b += p.b;
    }
    out
}

#[test]
fn batch_layout_and_collation() {
    let pairs = common::varied_pairs(24, 1);
    let source = Source::memory(pairs.clone(), 8).unwrap();
    let mut loader = Loader::new(source, config(8, 0, 1), LoaderState::default()).unwrap();
    assert_eq!(loader.dataset_len(), 24);
    assert_eq!(loader.batches_per_epoch(), 3);
    for batch in take(&mut loader, 6) {
        let (b, n) = (batch.b, batch.n);
        assert_eq!(b, 8);
        let min_n = batch.indices.iter().map(|&i| pairs[i].len()).min().unwrap();
        assert_eq!(n, min_n.min(100));
        assert_eq!(batch.xs.len(), b * n * 4);
        assert_eq!(batch.ys.len(), b * n);
        assert_eq!(batch.rs.len(), b * 9);
        assert_eq!(batch.ts.len(), b * 3);
        assert_eq!(batch.virt.len(), b * VIRTUAL_POINTS * 4);
        for (s, &i) in batch.indices.iter().enumerate() {
            let p = &pairs[i];
            assert_eq!(&batch.rs[s * 9..s * 9 + 9], p.r.as_flattened());
            assert_eq!(&batch.ts[s * 3..s * 3 + 3], &p.t);
            // Subsampled rows are distinct rows of the pair, with their own labels.
            let mut seen = HashSet::new();
            for k in 0..n {
                let row: [f32; 4] = batch.xs[(s * n + k) * 4..(s * n + k) * 4 + 4]
                    .try_into()
                    .unwrap();
                let at =
                    p.xs.iter()
                        .position(|x| *x == row)
                        .expect("row not from the pair");
                assert!(seen.insert(at), "sampled with replacement");
                assert_eq!(batch.ys[s * n + k], p.ys[at]);
            }
            // Virtual points satisfy the GT epipolar constraint.
            let e = p.essential();
            for v in batch.virt[s * 1600..(s + 1) * 1600].chunks_exact(4) {
                let x1 = nalgebra::Vector3::new(v[0].into(), v[1].into(), 1.0);
                let x2 = nalgebra::Vector3::new(v[2].into(), v[3].into(), 1.0);
                let r: f64 = x2.dot(&(e * x1));
                assert!(r.abs() < 1e-5, "virtual point off its epipolar line: {r}");
            }
        }
    }
}

#[test]
fn shards_are_disjoint_cover_the_epoch_and_union_to_the_global_batch() {
    for len in [48, 53] {
        let source = memory(len);
        let mut single =
            Loader::new(source.clone(), config(8, 0, 1), LoaderState::default()).unwrap();
        let bpe = single.batches_per_epoch() as usize;
        assert_eq!(bpe, len / 8);
        let reference = take(&mut single, 2 * bpe);
        for epoch in 0..2 {
            let perm = epoch_permutation(17, epoch as u64, len);
            let seen: Vec<usize> = reference[epoch * bpe..(epoch + 1) * bpe]
                .iter()
                .flat_map(|b| b.indices.clone())
                .collect();
            assert_eq!(seen, perm[..bpe * 8], "epoch {epoch} order");
        }
        for world in [1, 2, 4] {
            let ranks: Vec<Vec<Batch>> = (0..world)
                .map(|rank| {
                    let mut l = Loader::new(
                        source.clone(),
                        config(8, rank, world),
                        LoaderState::default(),
                    )
                    .unwrap();
                    take(&mut l, 2 * bpe)
                })
                .collect();
            for epoch in 0..2 {
                let mut all = Vec::new();
                for rank in &ranks {
                    for b in &rank[epoch * bpe..(epoch + 1) * bpe] {
                        assert_eq!(b.b, 8 / world);
                        all.extend_from_slice(&b.indices);
                    }
                }
                let distinct: HashSet<_> = all.iter().copied().collect();
                assert_eq!(distinct.len(), all.len(), "world {world}: shards overlap");
                assert_eq!(all.len(), bpe * 8, "world {world}: epoch not covered");
            }
            for (j, expected) in reference.iter().enumerate() {
                let parts: Vec<Batch> = ranks.iter().map(|r| r[j].clone()).collect();
                assert_eq!(&concat(&parts), expected, "world {world}, batch {j}");
            }
        }
    }
}

#[test]
fn resume_continues_the_uninterrupted_sequence() {
    let source = memory(29); // 3 batches of 8 per epoch, 5 pairs dropped
    let mut run = Loader::new(source.clone(), config(8, 0, 1), LoaderState::default()).unwrap();
    let mut states = vec![run.state()];
    let mut batches = Vec::new();
    for _ in 0..10 {
        batches.push(run.next().unwrap().unwrap());
        states.push(run.state());
    }
    assert_eq!(
        states[3],
        LoaderState {
            epoch: 1,
            batch_in_epoch: 0
        }
    );
    assert_eq!(
        states[5],
        LoaderState {
            epoch: 1,
            batch_in_epoch: 2
        }
    );
    // Epochs differ (a new permutation and new subsamples).
    assert_ne!(batches[0].indices, batches[3].indices);
    for j in [0, 1, 2, 3, 5, 6] {
        // The state goes through a checkpoint as JSON.
        let json = serde_json::to_string(&states[j]).unwrap();
        let state: LoaderState = serde_json::from_str(&json).unwrap();
        let mut resumed = Loader::new(source.clone(), config(8, 0, 1), state).unwrap();
        let rest = take(&mut resumed, 4);
        assert_eq!(rest, batches[j..j + 4], "resumed at batch {j}");
        assert_eq!(resumed.state(), states[j + 4]);
    }
    // Resuming a sharded run continues each rank's slice.
    let mut r1 = Loader::new(source.clone(), config(8, 1, 2), states[2]).unwrap();
    let got = take(&mut r1, 2);
    assert_eq!(got[0].indices, batches[2].indices[4..]);
    assert_eq!(got[1].indices, batches[3].indices[4..]);
}

#[test]
fn bad_configurations_are_rejected() {
    let err = |c, s| match Loader::new(memory(20), c, s) {
        Err(e) => e,
        Ok(_) => panic!("accepted"),
    };
    let e = err(config(3, 0, 4), LoaderState::default());
    assert!(
        matches!(e, DataError::Config(_)) && e.to_string().contains("smaller than the world size"),
        "{e}"
    );
    assert!(matches!(
        err(config(8, 2, 2), LoaderState::default()),
        DataError::Config(_)
    ));
    assert!(matches!(
        err(config(32, 0, 1), LoaderState::default()),
        DataError::Config(_)
    ));
    let past = LoaderState {
        epoch: 0,
        batch_in_epoch: 2,
    };
    assert!(matches!(err(config(8, 0, 1), past), DataError::Config(_)));
}

#[test]
fn a_bad_pair_in_a_dump_stops_the_loader_with_a_named_error() {
    let (_dir, path) = common::fixture_copy();
    {
        let f = hdf5::File::open_rw(&path).unwrap();
        let ds = f.dataset("ys/3").unwrap();
        let mut v = ds.read_raw::<f32>().unwrap();
        v[0] = f32::INFINITY;
        ds.write_raw(&v).unwrap();
    }
    // Shape and min-N problems of any pair of the global batch fail every rank alike.
    let strict = Source::dump(&path, 100_000).unwrap();
    let mut strict_rank1 = Loader::new(strict, config(40, 1, 2), LoaderState::default()).unwrap();
    let e = strict_rank1.next().unwrap().unwrap_err();
    assert!(matches!(e, DataError::TooFewPoints { .. }), "{e}");
    assert!(strict_rank1.next().is_none());
    // Bad values surface on the rank that reads the pair, naming file, pair and group.
    let holds_3 =
        |rank: usize| epoch_permutation(17, 0, 40)[rank * 20..(rank + 1) * 20].contains(&3);
    for rank in 0..2 {
        let source = Source::dump(&path, 8).unwrap();
        let mut loader = Loader::new(source, config(40, rank, 2), LoaderState::default()).unwrap();
        match loader.next().unwrap() {
            Err(e) => {
                assert!(holds_3(rank), "rank {rank}: {e}");
                assert!(
                    matches!(
                        e,
                        DataError::NonFinite {
                            pair: 3,
                            group: "ys",
                            ..
                        }
                    ),
                    "{e}"
                );
                assert!(e.to_string().contains("copy.hdf5") && e.to_string().contains("ys/3"));
                assert!(loader.next().is_none());
            }
            Ok(b) => assert!(!holds_3(rank) && !b.indices.contains(&3)),
        }
    }
}

#[test]
fn fixture_batches_and_prefetch() {
    let source = Source::dump(common::fixture(), 8).unwrap();
    let cfg = LoaderConfig {
        batch_size: 8,
        max_points: 2000,
        prefetch: 3,
        ..config(8, 0, 1)
    };
    let mut loader = Loader::new(source.clone(), cfg, LoaderState::default()).unwrap();
    let first = loader.next().unwrap().unwrap();
    let min_n = first
        .indices
        .iter()
        .map(|&i| source.pair_len(i).unwrap())
        .min()
        .unwrap();
    assert_eq!(first.n, min_n.min(2000));
    println!("fixture batch: b = {}, n = {}", first.b, first.n);
    // Once the worker has had time to fill the queue, batches come without waiting for disk.
    std::thread::sleep(std::time::Duration::from_millis(1500));
    let t = Instant::now();
    take(&mut loader, 3);
    let waited = t.elapsed();
    println!("3 prefetched batches took {waited:?}");
    assert!(waited.as_millis() < 50, "{waited:?}");
}

#[test]
fn eval_pass_is_whole_pairs_in_file_order() {
    let source = Source::dump(common::fixture(), 8).unwrap();
    let dump = corrmoe_data::Dump::open(common::fixture(), 8).unwrap();
    let eval = EvalPairs::new(source, 2).unwrap();
    assert_eq!(eval.len(), 40);
    let mut count = 0;
    for (i, item) in eval.enumerate() {
        let item = item.unwrap();
        let p = dump.read_pair(i).unwrap();
        assert_eq!(item.batch.indices, vec![i]);
        assert_eq!((item.batch.b, item.batch.n), (1, p.len()));
        assert_eq!(item.batch.xs, p.xs.as_flattened());
        assert_eq!(item.batch.ys, p.ys);
        assert_eq!(item.batch.virt.len(), VIRTUAL_POINTS * 4);
        assert_eq!(item.scene.as_deref(), Some("templeRing"));
        assert_eq!(item.name, p.name);
        count += 1;
    }
    assert_eq!(count, 40);
}

#[test]
fn virtual_points_lie_on_each_pair_s_true_epipolar_geometry() {
    for p in &common::varied_pairs(20, 3) {
        let e = p.essential();
        let points = corrmoe_geometry::virtual_points(&e);
        assert_eq!(points.len(), VIRTUAL_POINTS);
        let e = e / e.norm();
        for [x1, y1, x2, y2] in points {
            let r =
                nalgebra::Vector3::new(x2, y2, 1.0).dot(&(e * nalgebra::Vector3::new(x1, y1, 1.0)));
            assert!(r.abs() < 1e-9, "x2' E x1 = {r:e}");
        }
    }
}
